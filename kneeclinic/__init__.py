"""kneeclinic: knee rehabilitation on a soft pneumatic exoskeleton under Koopman MPC.

Plugin authors need two names from here: :data:`hookimpl` to mark hook
implementations, and the types in :mod:`kneeclinic.api`.
"""

from kneeclinic.hookspecs import hookimpl

__version__ = "0.1.0"
__all__ = ["hookimpl", "__version__"]
