"""The case studies, one sub-package each; importing this package registers every one of them."""

import importlib
import pkgutil

for _mod in pkgutil.iter_modules(__path__):
    if _mod.ispkg and not _mod.name.startswith("_"):
        importlib.import_module(f"{__name__}.{_mod.name}")
