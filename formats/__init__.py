"""On-disk dataset formats: the official LIBERO HDF5 demo layout (`formats.demos`, which CALVIN demos
share) and LeRobot v3 datasets (`formats.lerobot`: read, import into the HDF5 layout, export). Above
`common/`, below the simulators (their recorders write `formats.demos.Demo`s)."""
