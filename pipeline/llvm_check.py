"""Check that drjit's LLVM backend works (libLLVM > 15), without crashing the caller.

The probe runs in a child process: libLLVM 14/15 abort inside the JIT
("Cannot select: fminimum"), which would otherwise take the interpreter down.
"""

from __future__ import annotations

import subprocess
import sys

_PROBE = r"""
import drjit as dr
if not dr.has_backend(dr.JitBackend.LLVM):
    raise SystemExit("no-backend")
major = dr.detail.llvm_version()[0]
if major <= 15:
    raise SystemExit(f"old:{major}")
from drjit.llvm import Float
x = Float([1.0, 2.0, 3.0])
total = dr.sum(dr.minimum(x, 2.5))
assert abs(total[0] - 5.5) < 1e-6
print("ok", ".".join(map(str, dr.detail.llvm_version())))
"""

FIX = ("install libLLVM 16 or newer for drjit's LLVM backend "
       "(Debian: 'apt-get install libllvm19'; it is found automatically once installed)")


def probe() -> tuple[bool, str]:
    """Return (works, message) for drjit's LLVM backend, probed in a child process."""
    try:
        res = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True,
                             text=True, timeout=300)
    except subprocess.TimeoutExpired:
        return False, f"drjit LLVM probe timed out; {FIX}"
    out = (res.stdout + res.stderr).strip()
    if res.returncode == 0 and out.startswith("ok"):
        return True, f"drjit LLVM backend works (libLLVM {out.split()[1]})"
    if "no-backend" in out:
        return False, f"drjit found no libLLVM; {FIX}"
    if "old:" in out:
        return False, f"drjit found libLLVM {out.split('old:')[1].split()[0]} (too old, the JIT crashes); {FIX}"
    return False, f"drjit's LLVM backend failed (exit {res.returncode}); {FIX}"


def require_llvm() -> None:
    """Raise RuntimeError naming the fix if the LLVM backend is unusable."""
    ok, msg = probe()
    if not ok:
        raise RuntimeError(msg)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ok, msg = probe()
    if not ("--quiet" in argv and ok):
        print(("" if ok else "satpose: ") + msg, file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
