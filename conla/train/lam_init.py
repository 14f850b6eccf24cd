"""Where stage 1's model starts: ``init.from`` (a stage-1 export), ``init.parts`` (load only these
submodules of it) and ``init.freeze`` (keep these out of training); their checks before any work."""

from __future__ import annotations

from typing import Any

from conla.config import ConfigError
from conla.train.config import LAMInitConfig, Stage1Config


def start_from(model, init_state: str | None, init: LAMInitConfig) -> None:
    """Load ``init_state`` (all of it, or ``init.parts``; the rest stays as initialised) into
    ``model`` and freeze ``init.freeze``."""
    if init_state:
        from conla.models.io import LAM_KIND, load_state, read_export

        payload = read_export(init_state, LAM_KIND)
        state = payload["state_dict"]
        if init.parts is not None:
            state = {**model.state_dict(), **{k: v for k, v in state.items() if in_parts(k, init.parts)}}
        load_state(model, state, payload["file"], "model.*")
    for name in init.freeze:
        model.get_submodule(name).requires_grad_(False)


def in_parts(key: str, parts: list[str]) -> bool:
    """Whether state-dict key ``key`` belongs to one of the submodules named in ``parts``."""
    return any(key == part or key.startswith(f"{part}.") for part in parts)


def check_parts(cfg: Stage1Config) -> None:
    """A ConfigError unless every name of ``init.parts`` and ``init.freeze`` is a part of the LAM
    ``model.*`` builds (one with weights); built on the meta device, so nothing is allocated."""
    import torch

    from conla.models.lam import LatentActionModel

    names = [("init.parts", n) for n in cfg.init.parts or ()] + [("init.freeze", n) for n in cfg.init.freeze]
    if not names:
        return
    with torch.device("meta"):
        modules = dict(LatentActionModel(cfg.model).named_modules())
    for key, name in names:
        module = modules.get(name)
        if module is None or not any(True for _ in module.parameters()):
            top = sorted(
                n for n, m in modules.items() if n and "." not in n and any(True for _ in m.parameters())
            )
            raise ConfigError(
                f"{key}: {name!r} is not a part of this LAM with weights; its parts: {', '.join(top)} "
                "(or their submodules, e.g. encoder.patch_embed)"
            )


def check_part_shapes(cfg: Stage1Config, payload: dict[str, Any]) -> None:
    """With ``init.parts`` the rest of the model may differ from the export's (another codebook, say):
    only the weights of the parts loaded must be in the export, with the shapes ``model.*`` gives them."""
    import torch

    from conla.models.lam import LatentActionModel

    with torch.device("meta"):
        expected = LatentActionModel(cfg.model).state_dict()
    state = payload["state_dict"]
    for key, tensor in expected.items():
        if not in_parts(key, cfg.init.parts):
            continue
        if key not in state:
            raise ConfigError(f"init.parts: {key} is not in {payload['file']}")
        if tuple(state[key].shape) != tuple(tensor.shape):
            raise ConfigError(
                f"init.parts: {key} is {tuple(state[key].shape)} in {payload['file']} and "
                f"{tuple(tensor.shape)} in the model of model.*; the parts loaded must have the same shapes"
            )
