"""LIBERO on robosuite/MuJoCo: the environment (`env`), scenes and wide placements (`placement`,
`privileged`), BDDL goal predicates (`bddl_goals`), the scripted expert (`expert`), the rollout recorder
(`record`) and multi-view pretraining sets (`multiview`). Registered in sims/suites.py as `libero`."""
