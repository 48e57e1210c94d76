"""The discrete shell energy W[s, t] = W_mem + eta W_bend with its first and second
derivatives, the element kernels it runs on, and the sparse sums that assemble them.
"""

from .deformation_energy import (
    DeformationEnergy,
)
from .element_kernels import (
    compiled_executables,
)
from .shell_energy import (
    DEFAULT_ETA,
    ShellEnergy,
    reference_length,
)

__all__ = [
    "DEFAULT_ETA",
    "DeformationEnergy",
    "ShellEnergy",
    "compiled_executables",
    "reference_length",
]
