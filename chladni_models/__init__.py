"""chladni-models: plate models, particle tracking, simulation and model-free control on Chladni plates.

Coordinates are millimetres, origin at the plate's top-left corner as the camera sees it, x right, y down.
The most used names are importable from here; :mod:`chladni_models.api` groups everything public by stage.
Importing the package registers the Gymnasium environment ``"chladni/PlateManipulation-v0"``.
"""

from . import envs  # registers the Gymnasium environment
from ._version import __version__
from .errors import InputError
from .plate_model import PlateModel
from .simulator import Simulator

__all__ = ["InputError", "PlateModel", "Simulator", "__version__", "envs"]
