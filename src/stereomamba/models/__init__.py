"""Model definitions; importing this package registers every model in the registry."""
from . import stereomamba  # noqa: F401  (registers the StereoMamba variants)
