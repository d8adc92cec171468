"""chladni-models: plate models, particle tracking, simulation and model-free control on Chladni plates.

Coordinates are millimetres, origin at the plate's top-left corner as the camera sees it, x right, y down.
The most used names are importable from here; :mod:`chladni_models.api` groups everything public by stage.
"""

__version__ = "0.1.0"

from .errors import InputError
from .plate_model import PlateModel

__all__ = ["InputError", "PlateModel", "__version__"]
