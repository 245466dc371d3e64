"""Networks, training and inference. `from policy import from_pretrained` loads a trained policy (policy/pretrained.py)."""


def __getattr__(name: str):   # lazy: `import policy.x` stays light (no torch) until a policy is loaded
    if name in ("from_pretrained", "save_pretrained", "Policy"):
        from . import pretrained
        return getattr(pretrained, name)
    raise AttributeError(f"module 'policy' has no attribute {name!r}")
