"""Model definitions; importing this package registers every model in the registry."""
from . import sgbm  # noqa: F401  (registers sgbm)
from . import stereomamba  # noqa: F401  (registers the StereoMamba variants)
