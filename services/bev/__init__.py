"""The BEV accumulator (DESIGN §7 bev): `config` (BevConfig, presets small/paper), `render` (the one renderer:
render_bev, crop_scan, render_window from scratch; numba kernels), `core` (BevAccumulator: the incremental
window). Training renders a frame with crop_scan + render_window; the node uses BevAccumulator. The bus
adapter is `node`.
"""
