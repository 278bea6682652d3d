"""Differentially flat models: the flat maps, the input box and the plant's step of each.

| module                 | holds                                                                 |
|------------------------|-----------------------------------------------------------------------|
| `flat`                 | `FlatSystem`, the protocol every model implements (eq. 3-6)           |
| `ackermann`            | `Ackermann`, the paper's car (eq. 13-16)                              |
| `double_integrator`    | `DoubleIntegrator`, a planar point mass                               |
| `quadrotor`            | `Quadrotor`, the rigid body with thrust and two body rates            |
| `quadrotor_maps`       | its flat maps and body frames, compiled kernels on batches            |
| `quadrotor_inner_loop` | its plant's step: the jerk held over dt, clipped, RK4                 |
| `quadrotor_limits`     | the quadrotor's thrust, tilt, speed and acceleration limits as rows   |
| `lqr`                  | the discrete LQR gain behind the CLF cost and the nominal controllers |

The bottom layer with ``barriers``: imports only ``fmpc_shield._validate``, ``fmpc_shield._jit``
and ``fmpc_shield.errors``.
"""

from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.double_integrator import DoubleIntegrator
from fmpc_shield.models.flat import FlatSystem
from fmpc_shield.models.quadrotor import Quadrotor

__all__ = ["Ackermann", "DoubleIntegrator", "FlatSystem", "Quadrotor"]
