"""Concrete models stated in CasADi-compatible form, each with its parameter file."""
