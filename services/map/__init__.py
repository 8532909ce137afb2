"""The NDT map build (DESIGN §7 mcl: System 2's map): `core` (NdtMapBuilder: training scans at ground-truth
poses -> NdtMap, pure), `view` (the PNG top view), `__main__` (`hyloc map build|info`: reads the sessions,
writes the file). The artifact itself (format, load/save, NdtMapConfig) is common.ndt_map.
"""
