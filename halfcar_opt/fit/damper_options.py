"""Units and constraint names of ``fit damper``, kept free of heavy imports so the command line
can build its parser without loading pandas and SciPy."""

#: Scale factors to SI of the accepted input units.
VELOCITY_UNITS = {"m/s": 1.0, "cm/s": 1e-2, "mm/s": 1e-3}
FORCE_UNITS = {"N": 1.0, "kN": 1e3}
DISPLACEMENT_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
#: Constrained polynomial fits.
CONSTRAINTS = ("none", "passive", "monotone", "split")
