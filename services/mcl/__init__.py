"""System 2: NDT Monte Carlo localisation (DESIGN §7 mcl).

Core modules: `config` (MclConfig), `ndt_score` (the batched D2D likelihood kernel), `motion` (odometry
motion model), `resampling`, `seeding` (seed, pose and uniform particles), `core` (Algorithm 1: NdtMcl).
The bus adapter is `node`. The map artifact is common.ndt_map, the shared voxel numerics common.ndt_cells,
and the map build services/map (`hyloc map build|info`).
"""
