"""Model definitions; importing this package registers every model in the registry."""
from . import gwcnet  # noqa: F401  (registers gwcnet-g, gwcnet-gc)
from . import sgbm  # noqa: F401  (registers sgbm)
from . import stereomamba  # noqa: F401  (registers the StereoMamba variants)
