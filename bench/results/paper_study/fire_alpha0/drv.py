# bench/jamming_diag.py with FIRE's class constants from the environment (FIRE_N_DELAY=20 ...)
import os
import runpy
import sys

sys.argv = sys.argv[1:]
import petsc4py  # noqa: E402

petsc4py.init(sys.argv)   # before gran_petsc imports PETSc: the options must reach it
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../../.."))
from gran_petsc.equilibrium import Fire  # noqa: E402

for k in ("N_DELAY", "F_INC", "F_DEC", "F_ALPHA"):
    if "FIRE_" + k in os.environ:
        setattr(Fire, k, type(getattr(Fire, k))(os.environ["FIRE_" + k]))
        print("set", k, getattr(Fire, k))
runpy.run_path(sys.argv[0], run_name="__main__")
