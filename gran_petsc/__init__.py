"""gran-petsc: static die compaction of elastic spheres on PETSc/MPI.

Data flows one way: scene -> bed -> walls/contacts -> contact law -> nonlocal sweep
-> assembly -> equilibrium solve -> load stepping -> output -> postprocess.
Reference: M. Gonzalez, A.M. Cuitino, JMPS 91 (2016) 1-17, doi:10.1016/j.jmps.2016.03.021.
"""

__version__ = "0.1.0"
