"""sitl_core."""
