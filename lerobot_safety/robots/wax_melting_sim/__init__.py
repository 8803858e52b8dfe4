"""The ``wax_melting_sim`` robot type: the Wax Melting simulation as a LeRobot ``Robot``."""
