"""The ``hj_filter`` policy type (see its configuration / modeling / processor modules)."""
