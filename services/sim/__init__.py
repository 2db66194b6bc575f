"""The field simulator: one seeded cabbage field seen by the camera and the Livox Mid-40.

Entry points: `services.sim.sim.FieldSim` (scene, time base, rendering, LiDAR casting, truth),
`services.sim.camera` (``sim://`` camera and point sources), `services.sim.ranging.RangingBench`,
`services.sim.dataset.generate_dataset`, ``python -m services.sim`` (truth publisher). See README.md.
"""
