"""The ``rice_demonstrator`` policy type (see its configuration / modeling / processor modules)."""
