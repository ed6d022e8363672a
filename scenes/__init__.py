"""satpose scenes: scenario files and their loader, the target model, materials, lighting."""
