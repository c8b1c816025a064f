"""fabric_jax: A-POMDP short-term and ABPS long-term adaptation for collaborative robots, in JAX.

Importing the package is cheap: subpackages are imported on use, and MJX is only
imported by ``fabric_jax.sim`` when a physics scene is built.
"""

__version__ = "0.1.0"
