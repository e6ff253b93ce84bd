"""Inverse dynamics and static optimization: inputs, ID, per-frame SO (rigid and deformable)."""

from readysim_mj.so.deformable import *  # noqa: F403
from readysim_mj.so.deformable import __all__ as _deformable_all
from readysim_mj.so.inputs import *  # noqa: F403
from readysim_mj.so.inputs import __all__ as _inputs_all
from readysim_mj.so.inverse_dynamics import *  # noqa: F403
from readysim_mj.so.inverse_dynamics import __all__ as _id_all
from readysim_mj.so.problem import *  # noqa: F403
from readysim_mj.so.problem import __all__ as _problem_all

__all__ = [*_inputs_all, *_id_all, *_problem_all, *_deformable_all]
