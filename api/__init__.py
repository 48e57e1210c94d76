"""shellpga.api."""
