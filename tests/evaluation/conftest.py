import numpy as np
import pytest


@pytest.fixture
def box():
    """A 20 cm cube one metre in front of the camera, identity rotation."""
    return np.eye(3), np.array([0.0, 0.0, 1.0]), np.array([0.2, 0.2, 0.2])
