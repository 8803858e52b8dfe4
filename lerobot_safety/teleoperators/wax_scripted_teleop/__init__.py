"""The ``wax_scripted_teleop`` teleoperator type: the scripted Wax Melting operator for ``wax_melting_sim``."""
