"""Simulator layer: one subpackage per simulator (`sims.libero`, `sims.calvin`: environment, scenes,
scripted expert, recorder) and, at this root, what they share: the suite and simulator registry
(`suites`), named camera views (`views`), the geometry render (`geometry`), the simulator worker pool
(`pool`, `threads`), headless GL setup (`gl`), recorder rows (`record`) and the gymnasium environments
(`gym_env`). Below it: `formats/` (dataset formats) and `common/` (conventions, file helpers). Modules
that import MuJoCo call `sims.gl.configure_gl()` first (the headless GL backend must be chosen before
MuJoCo is imported), so importing the registry costs no GL probe. A new simulator is one subpackage
plus one `Simulator(...)` line in sims/suites.py."""
