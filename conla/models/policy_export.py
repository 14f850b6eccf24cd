"""The check every user of a stage-3 policy export runs before any work (``conla serve``,
``conla simulate``): the folder holds a complete policy with an action head."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from conla.config import ConfigError

# The files `ConLAPolicy.from_pretrained` reads for an action-head export (policy.json is checked apart);
# an autoregressive export also has its fed-back token embeddings. An export written before safetensors
# has head.pt and feedback.pt in their place (`export_file`).
EXPORT_FILES = ("vlm/config.json", "head.safetensors", "action_bins.json")
AUTOREGRESSIVE_FILES = ("feedback.safetensors",)


def check_action_export(init_from: str | None, use: str) -> tuple[Path, dict[str, Any]]:
    """The resolved export folder and its spec, once it holds a complete action-head policy; ``use``
    (``"serve"``, ``"simulate"``) ends the message for a stage-2 export."""
    from conla.models.policy import PolicyLoadError, export_file, read_policy_spec

    if not init_from:
        raise ConfigError("init.from: give the policy export folder of `conla stage3` (<output.dir>/export)")
    folder = Path(init_from).expanduser().resolve()
    if not folder.is_dir():
        raise ConfigError(f"init.from: {folder} does not exist; give the export/ folder of `conla stage3`")
    try:
        payload = read_policy_spec(folder)
    except PolicyLoadError as err:
        raise ConfigError(f"init.from: {err}") from None
    head = payload.get("spec", {}).get("head")
    if head != "action":
        raise ConfigError(
            f"init.from: {folder} is a policy with a {head!r} head (a stage-2 export): it predicts latent "
            f"action tokens, not robot actions; finetune it with `conla stage3` and {use} that export"
        )
    # An export from before `decoding` was recorded was trained (and loads) as parallel.
    decoding = payload.get("spec", {}).get("decoding", "parallel")
    needed = EXPORT_FILES + (AUTOREGRESSIVE_FILES if decoding == "autoregressive" else ())
    missing = [name for name in needed if not export_file(folder, name).is_file()]
    if missing:
        raise ConfigError(f"init.from: {folder} lacks {', '.join(missing)}; export the policy again")
    return folder, payload["spec"]
