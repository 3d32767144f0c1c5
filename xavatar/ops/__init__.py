"""Low-level geometric operations shared by the layers above (no xavatar imports)."""
