"""The ``safety_shield`` policy type (see its configuration / modeling / processor modules)."""
