"""chladni-models: plate models, particle tracking, simulation and model-free control on Chladni plates.

Coordinates are millimetres, origin at the plate's top-left corner as the camera sees it, x right, y down.
The most used names are importable from here; :mod:`chladni_models.api` groups everything public by stage.
Importing the package registers the Gymnasium environments ``"chladni/PlateManipulation-v0"`` (one or a few
particles to targets, :mod:`chladni_models.simulation.env`) and ``"chladni/ShapeAssembly-v0"`` (many particles into a
shape, :mod:`chladni_models.assembly.env`).

The library is laid out by pipeline stage, one package each: :mod:`~chladni_models.core` (what every stage
shares), :mod:`~chladni_models.plates`, :mod:`~chladni_models.recordings`, :mod:`~chladni_models.tracking`,
:mod:`~chladni_models.fitting`, :mod:`~chladni_models.simulation`, :mod:`~chladni_models.learning`,
:mod:`~chladni_models.runs`, :mod:`~chladni_models.report`, :mod:`~chladni_models.rig`,
:mod:`~chladni_models.assembly` and :mod:`~chladni_models.sweep`.
"""

from chladni_models._version import __version__
from chladni_models.assembly import env as _assembly_env  # noqa: F401
from chladni_models.core.errors import InputError
from chladni_models.plates.model import PlateModel

# Imported for their registration of the Gymnasium ids (each env registers its own).
from chladni_models.simulation import env as _plate_env  # noqa: F401
from chladni_models.simulation.simulator import Simulator

__all__ = ["InputError", "PlateModel", "Simulator", "__version__"]
