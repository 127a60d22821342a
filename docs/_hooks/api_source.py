"""mkdocs hook: a folder in which griffe (mkdocstrings) finds the `smartpretrain.*` modules.

The package maps its top-level folders onto one import name (schema/ -> smartpretrain.schema, setup.py's
package_dir), and the editable install resolves that mapping with an import hook that griffe's static finder does not
run. So before the build this hook links each layer's folder, as the installed package resolves it (the folders of
this checkout when the package is not installed), under build/docs-api/smartpretrain/, the path mkdocs.yml gives
mkdocstrings. The links are rebuilt on every build, so they never point at another checkout.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from mkdocs.plugins import event_priority

LAYERS = ("schema", "convert", "train")


def layer_folder(layer: str, checkout: Path) -> Path:
    """Where `smartpretrain.<layer>` is imported from; this checkout's folder when it is not installed."""
    try:
        spec = importlib.util.find_spec(f"smartpretrain.{layer}")
    except ModuleNotFoundError:
        spec = None
    if spec is not None and spec.submodule_search_locations:
        return Path(next(iter(spec.submodule_search_locations)))
    return checkout / layer


@event_priority(100)  # before mkdocstrings' on_config, which reads the handler's paths
def on_config(config, **kwargs):
    checkout = Path(config.config_file_path).resolve().parent
    package = checkout / "build" / "docs-api" / "smartpretrain"
    package.mkdir(parents=True, exist_ok=True)
    for layer in LAYERS:
        link = package / layer
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(layer_folder(layer, checkout), target_is_directory=True)
    return config
