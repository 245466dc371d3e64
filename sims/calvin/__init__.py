"""CALVIN env D on PyBullet: the environment, its 8 tasks and scenes (`env`), the scripted expert
(`expert`), the rollout recorder (`record`), the importer of CALVIN's official dataset (`dataset`) and
the install of calvin_env into the venv (`install`). Registered in sims/suites.py as `calvin`."""
