from services.rig.rig import Rig, RigError

__all__ = ["Rig", "RigError"]
