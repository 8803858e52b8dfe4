"""The ``safety_vit_wm`` policy type (see its configuration / modeling / processor modules)."""
