"""satpose estimators: the pure numpy/scipy back end (paper sections 3-5).

Never imports mitsuba, cv2 or trimesh.
"""
