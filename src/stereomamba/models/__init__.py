"""Model definitions; importing this package registers every model in the registry."""

# each module registers its entries on import: gwcnet-g/-gc, sgbm, the StereoMamba variants, default
from . import gwcnet, pretrained, sgbm, stereomamba  # noqa: F401
