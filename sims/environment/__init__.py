"""The flight environment: wind (mean, shear, Dryden turbulence, gusts) and external disturbances."""
