"""Vulkan for SAPIEN: the project's lavapipe (Mesa 25, CPU) unless ``VK_ICD_FILENAMES`` is set.

SAPIEN needs a Vulkan driver even for state-only runs, and Debian 12's own Mesa 22 lavapipe is too old
for it. ``make install`` (tools/fetch_vulkan.sh) unpacks Mesa 25's lavapipe into ``.cache/vulkan``
of the checkout and writes ``lvp_icd.json`` there; :func:`ensure_vulkan` points ``VK_ICD_FILENAMES``
at it when the variable is unset (a GPU node with its own driver sets nothing and needs nothing).
It must run before SAPIEN is imported.
"""

from __future__ import annotations

import os
from pathlib import Path

from conla.config import UserError

ICD_ENV = "VK_ICD_FILENAMES"
DIR_ENV = "CONLA_VULKAN_DIR"  # another folder written by tools/fetch_vulkan.sh
REPO = Path(__file__).resolve().parents[2]


def project_icd() -> Path:
    return Path(os.environ.get(DIR_ENV) or REPO / ".cache" / "vulkan") / "lvp_icd.json"


def ensure_vulkan(render_backend: str = "cpu") -> str | None:
    """The ICD file in use: ``VK_ICD_FILENAMES`` when set, else the project's lavapipe (set now).
    With ``render_backend="gpu"`` and nothing set, None: the system's driver (a GPU node's)."""
    if os.environ.get(ICD_ENV):
        return os.environ[ICD_ENV]
    icd = project_icd()
    if icd.is_file():
        os.environ[ICD_ENV] = str(icd)
        return str(icd)
    if render_backend == "gpu":
        return None
    raise UserError(
        f"no Vulkan driver for the simulator's CPU renderer: {icd} is missing. Run `make install` "
        f"(or tools/fetch_vulkan.sh) to unpack Mesa 25's lavapipe there, or set {ICD_ENV} to a "
        "Vulkan ICD json of a driver SAPIEN accepts"
    )
