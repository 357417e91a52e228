import numpy as np
import pytest

from sphshell.geometry import cylindrical_panel, rectangular_plate
from sphshell.material import ElasticMaterial
from sphshell.model import model_from_geometry

STEEL = ElasticMaterial(210000.0, 0.3, 7.85e-9)


@pytest.fixture(scope="session")
def steel():
    return STEEL


@pytest.fixture(scope="session")
def plate_model():
    """A 20 x 8 flat plate, 2 mm thick, unequal spacings."""
    return model_from_geometry(rectangular_plate(40.0, 12.0, 20, 8), 2.0, STEEL)


@pytest.fixture(scope="session")
def panel_model():
    """A curved cylindrical panel (radius 50, 90 degrees), 1 mm thick."""
    g = cylindrical_panel(50.0, 40.0, np.pi / 2, 25, 16)
    return model_from_geometry(g, 1.0, STEEL)
