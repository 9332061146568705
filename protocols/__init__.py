"""The named reference-trajectory protocols, shipped as package data (TOML files)."""
