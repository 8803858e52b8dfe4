"""The ``safety_rssm`` policy type (see its configuration / modeling / processor modules)."""
