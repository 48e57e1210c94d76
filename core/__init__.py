"""shellpga.core."""
