"""Privileged simulator state for the diagnostic `POLICY=state` control (never a baseline).

The object state of a LIBERO task is the qpos of the joints of its objects of interest (the BDDL
problem's `obj_of_interest`, e.g. the target and the basket; see task_layout): 7 numbers (position,
wxyz quaternion) per free object, 1 per hinge/slide of an articulated fixture (drawer, door, knob). It is read straight out of the flat MuJoCo state that demos store as `states` and that
the environment returns as `obs["state"]`:

    flat state = [time, qpos (nq), qvel (nv)]          (robosuite MjSimState.flatten)

so the feature stage (from the HDF5 `states`) and evaluation (from the live `obs["state"]`) apply
the same index. The index is a property of the task's MuJoCo model; it is computed once per task from
a non-rendering environment and stored with the feature store and the checkpoint.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

ROBOT_PREFIXES = ("robot0_", "gripper0_", "mount0_")
QPOS_WIDTH = {0: 7, 1: 4, 2: 1, 3: 1}     # mjJNT_FREE, BALL, SLIDE, HINGE


def position_offsets(names: list[str]) -> list[int]:
    """Offsets in the object state where a free joint's xyz position starts (its 'joint[0]')."""
    return [i for i, n in enumerate(names) if n.endswith("[0]") and i + 6 < len(names) and names[i + 6].endswith("[6]")
            and names[i + 6][:-3] == n[:-3]]


def object_state_layout(model, objects: list[str] | None = None) -> tuple[list[int], list[str]]:
    """(indices into the flat state, names 'joint[i]') of the non-robot joints' qpos: every one, or with
    `objects` only the joints of those objects (joint 'basket_1_joint0' belongs to object 'basket_1'),
    in the order `objects` names them."""
    joints = []
    for j in range(model.njnt):
        name = model.joint_id2name(j) or f"joint{j}"
        if name.startswith(ROBOT_PREFIXES):
            continue
        if objects is not None:
            owner = [k for k, o in enumerate(objects) if name == o or name.startswith(o + "_")]
            if not owner:
                continue
            joints.append((owner[0], j, name))
        else:
            joints.append((0, j, name))
    index, names = [], []
    for _, j, name in sorted(joints):
        adr, width = int(model.jnt_qposadr[j]), QPOS_WIDTH[int(model.jnt_type[j])]
        index += [1 + adr + k for k in range(width)]      # +1: the flat state starts with time
        names += [f"{name}[{k}]" for k in range(width)]
    return index, names


@lru_cache(maxsize=None)
def task_layout(suite: str, task: int) -> tuple[tuple[int, ...], int, tuple[int, ...]]:
    """(object-state index, flat state length, free-object position offsets) of a LIBERO task, from a
    non-rendering environment. The state is that of the task's objects of interest (the BDDL
    problem's `obj_of_interest`: LIBERO-Object's target and basket), in that order, so slot k means
    the same role in every task; a task whose objects of interest have no joint falls back to every
    non-robot joint. Why not every object: over `wide` placements the distractors move too, and 50
    demos per task are few enough that a control fed their poses memorises demos by them (validation
    loss no better than the blind control's, issue 14)."""
    from sims.libero.env import LiberoEnv
    env = LiberoEnv(suite, task, render=False)
    try:
        model = env.sim.model
        index, names = object_state_layout(model, list(env.objects_of_interest))
        if not index:
            index, names = object_state_layout(model)
        return tuple(index), 1 + model.nq + model.nv, tuple(position_offsets(names))
    finally:
        env.close()


def object_state(states: np.ndarray, index, width: int) -> np.ndarray:
    """Flat MuJoCo states [..., S] -> object state [..., width] float32, zero-padded past len(index)."""
    states = np.asarray(states)
    out = np.zeros(states.shape[:-1] + (width,), dtype=np.float32)
    out[..., :len(index)] = states[..., list(index)]
    return out
