"""Numba 2D discrete element engine for granular sandbox experiments (see DESIGN.md)."""
