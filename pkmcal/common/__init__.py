"""What every layer shares: atomic writes, TOML reading, input checks, the fixed-point inversion,
grey conversion and the deprecated-path aliases. Nothing here imports another part of pkmcal."""
