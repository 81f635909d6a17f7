"""Base placers: MoFlo and the baselines it is measured against."""
