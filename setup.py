"""The package list, derived: every folder under the three layers that holds an `__init__.py` is installed as
`smartpretrain.<dotted path>` (pyproject.toml holds everything else). A new sub-package needs no edit here."""

from pathlib import Path

from setuptools import setup

LAYERS = ("schema", "convert", "train")  # the design card's top-level folders, one import name
ROOT = Path(__file__).resolve().parent


def layer_packages() -> list[str]:
    return sorted(".".join(("smartpretrain", *init.parent.relative_to(ROOT).parts))
                  for layer in LAYERS for init in (ROOT / layer).rglob("__init__.py"))


if __name__ == "__main__":  # setuptools runs this file as __main__; a test imports layer_packages
    setup(packages=layer_packages(), package_dir={f"smartpretrain.{layer}": layer for layer in LAYERS})
