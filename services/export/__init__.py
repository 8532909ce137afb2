"""Exporters of hyloc recordings: Foxglove-typed MCAP, TUM trajectories, and a top-view PNG of a Foxglove export."""
