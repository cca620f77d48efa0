"""Model definitions; importing this package registers every model in the registry."""
