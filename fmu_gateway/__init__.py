"""fmu_gateway."""
