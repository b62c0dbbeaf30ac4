"""pytorch-kinematics chain construction (float64) and batched FK / Jacobian helpers.

pytorch-kinematics 0.10 parses joint origins and axes in float32 (`_convert_transform`), so a
chain moved to float64 would still carry float32-rounded offsets (~1e-8 m). `build_chain`
therefore overwrites the chain's static offsets and axes with the loader's float64 values, after
checking that they agree with what pytorch-kinematics parsed.
"""
from __future__ import annotations

import copy

import numpy as np
import pytorch_kinematics as pk
import torch

from .urdf_model import UrdfModel


def build_chain(model: UrdfModel, ee_link: str, joint_names: tuple[str, ...], root: str) -> pk.SerialChain:
    """Serial chain root -> ee_link in float64 on the CPU, with exact float64 offsets."""
    try:
        chain = pk.build_serial_chain_from_urdf(model.text, end_link_name=ee_link, root_link_name=root)
    except Exception as e:  # pk's own parser is stricter in places; keep the file name in the error
        raise ValueError(f"{model.path.name}: pytorch-kinematics cannot build the chain ({e})") from None
    chain = chain.to(dtype=torch.float64)
    names = tuple(chain.get_joint_parameter_names())
    if names != joint_names:
        raise ValueError(f"{model.path.name}: pytorch-kinematics joint order {names} differs from {joint_names}")
    by_child = {j.child: j for j in model.joints}
    offsets = chain._static_offsets.clone()
    axes = chain.axes.clone()
    for name, idx in chain.frame_to_idx.items():
        if name == root:
            exact = np.eye(4)
        else:
            j = by_child[name]
            exact = j.origin
            if j.type != "fixed":
                axes[joint_names.index(j.name)] = torch.as_tensor(j.axis)
        exact = torch.as_tensor(exact, dtype=torch.float64)
        if not torch.allclose(offsets[idx], exact, atol=1e-6):
            raise ValueError(f"{model.path.name}: pytorch-kinematics offset of frame '{name}' disagrees "
                             "with the URDF parse")
        offsets[idx] = exact
    if not torch.allclose(axes, chain.axes, atol=1e-6):
        raise ValueError(f"{model.path.name}: pytorch-kinematics joint axes disagree with the URDF parse")
    chain._static_offsets = offsets
    chain.axes = axes
    chain._serial_dof_axes = axes[[names.index(n) for n in joint_names]].clone()
    return chain


def chain_on(cache: dict, chain: pk.SerialChain, device: torch.device, dtype: torch.dtype) -> pk.SerialChain:
    """A copy of `chain` on (device, dtype), cached in `cache`."""
    key = (str(device), dtype)
    if key not in cache:
        cache[key] = chain if (str(device) == "cpu" and dtype == torch.float64) else \
            copy.deepcopy(chain).to(dtype=dtype, device=device)
    return cache[key]


def as_joint_batch(q, n: int) -> tuple[torch.Tensor, tuple[int, ...]]:
    """q [..., n] (tensor or array-like) -> (q as [B, n] floating tensor, leading shape)."""
    if not torch.is_tensor(q):
        q = torch.as_tensor(np.asarray(q, dtype=np.float64))
    if not torch.is_floating_point(q):
        q = q.to(torch.float64)
    if q.ndim == 0 or q.shape[-1] != n:
        raise ValueError(f"q must have shape [..., {n}], got {tuple(q.shape)}")
    lead = tuple(q.shape[:-1])
    return q.reshape(-1, n), lead
