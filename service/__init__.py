"""shellpga.service."""
