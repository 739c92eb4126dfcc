"""The cart-pole plant: FMI 2.0 FMU sources, builder, Python reference model and stepping wrapper."""
