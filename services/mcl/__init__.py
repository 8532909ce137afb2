"""System 2: NDT Monte Carlo localisation (DESIGN §7 mcl).

Core modules: `config` (NdtMapConfig, MclConfig), `cells` (points -> NDT cells), `ndt_map` (the map
artifact and its grid index), `ndt_score` (the batched D2D likelihood kernel), `motion` (odometry motion
model), `resampling`, `seeding` (seed, pose and uniform particles), `core` (Algorithm 1: NdtMcl),
`map_cli` and `map_view` (`hyloc map build|info`, the PNG top view). The bus adapter is `node`.
"""
