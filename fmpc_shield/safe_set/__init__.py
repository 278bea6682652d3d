"""The convex safe-set approximation of Section III: a polytope of unit rows around ``z_t``.

| module               | holds                                                              |
|----------------------|--------------------------------------------------------------------|
| `approximation`      | `approximate_safe_set`: the stretch (eq. 9), contacts, keep-in rows |
| `polytope`           | `Polytope`, the set ``A z <= b`` with unit rows                    |
| `contacts`           | the contact point of each keep-out barrier, one solver per kind    |
| `quadratic_contacts` | the compiled batched contact solver of the ellipses and ellipsoids |
| `polyhedral_contacts`| the compiled exact contacts of convex polygons and 3-D boxes       |
| `keep_in`            | keep-in facets (eq. 10): exact for boxes and polygons, else a hull |
| `positions`          | `position_dim` per kind, `check_flat_dims` of a scene              |

Imports ``barriers`` and the utilities below it, nothing of the models or the certificates.
"""

from fmpc_shield.safe_set.approximation import approximate_safe_set
from fmpc_shield.safe_set.polytope import Polytope

__all__ = ["Polytope", "approximate_safe_set"]
