"""Simulator layer, the bottom of the project: conventions, file helpers, suites, views, environments,
the scripted expert, demo files and the simulator worker pool. Modules that import MuJoCo call
`sims.gl.configure_gl()` first (the headless GL backend must be chosen before MuJoCo is imported), so
importing the light modules here (conventions, files, suites) costs no GL probe."""
