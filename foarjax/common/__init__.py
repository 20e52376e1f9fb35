"""Helpers every layer may use: no MuJoCo, nothing of the project above them."""
