"""Deprecated: the data layer's old home, kept so that code written for fastv2c 0.3 keeps working.

In 0.4 the data layer moved into rooms with one concern each: :mod:`fastv2c.datasets` (the data
sets on disk and their readers), :mod:`fastv2c.synth` (the synthetic generator and its writers),
:mod:`fastv2c.store` (the frame store, its jobs and the torch dataset) and :mod:`fastv2c.workers`.
Importing an old path, ``import fastv2c.data.store`` or ``from fastv2c.data import msra``, gives the
module at its new path (the very same module object, so every name in it is the same object) and
warns with a DeprecationWarning that names the new path. :data:`MOVED` lists them all.

There are no files behind the old paths, only this finder: a file left at an old path would keep
git from following the moves.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

#: Old submodule of ``fastv2c.data`` -> the module it now is.
MOVED = {
    "centers": "fastv2c.store.centers",
    "dataset": "fastv2c.store.torch_dataset",
    "depth_png": "fastv2c.datasets.depth_png",
    "full_frames": "fastv2c.datasets.full_frames",
    "hand_model": "fastv2c.synth.hand_model",
    "layouts": "fastv2c.datasets.layouts",
    "msra": "fastv2c.datasets.msra",
    "msra_format": "fastv2c.datasets.msra_format",
    "preprocess": "fastv2c.store.build",
    "render": "fastv2c.synth.render",
    "store": "fastv2c.store.frame_store",
    "synth": "fastv2c.synth.generator",
    "synth_layouts": "fastv2c.synth.layout_writers",
    "voxelize_store": "fastv2c.store.voxelize",
    "workers": "fastv2c.workers",
}


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds ``fastv2c.data.<old>`` and loads it as the module at its new path, with a warning."""

    def __init__(self):
        self._spec_of = {}  # old name -> the module's own spec, while the import system holds the old one

    def find_spec(self, fullname, path=None, target=None):
        package, _, name = fullname.rpartition(".")
        if package != __name__ or name not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        new = MOVED[spec.name.rpartition(".")[2]]
        room = new if new == "fastv2c.workers" else new.rpartition(".")[0]
        # stacklevel 2 names the line that imports: the import machinery's own frames are skipped.
        warnings.warn(f"{spec.name} is deprecated and will be removed: import from {room} instead "
                      f"(the module is {new} since fastv2c 0.4)", DeprecationWarning, stacklevel=2)
        module = importlib.import_module(new)
        self._spec_of[spec.name] = module.__spec__
        return module

    def exec_module(self, module):
        # The module ran at its new path already; the import system set its __spec__ to the old
        # name's, so give it back its own.
        module.__spec__ = self._spec_of.pop(module.__spec__.name, module.__spec__)


if not any(isinstance(finder, _MovedModules) for finder in sys.meta_path):
    sys.meta_path.insert(0, _MovedModules())
