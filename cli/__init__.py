"""shellpga.cli."""
