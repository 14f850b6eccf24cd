"""The policy of stages 2 and 3: a LLaVA-style vision-language model with a linear head.

The input is ``O_t`` and the instruction in a fixed prompt; the output is ``K`` tokens read off the
language model's last hidden states at ``K`` query slots that end the sequence::

    [bos] <image> x S  "In: What action should the robot take to {instruction}?\\nOut:"  <query> x K

Stage 2 puts a latent action head on it (vocabulary 8, K = 4: the stage-1 codes); stage 3 replaces it
with an action head (K = 7: 256 bins for each continuous dimension, 2 classes for the gripper). The
K slots are decoded in one forward pass (the causal LM lets slot k see slots < k), so a prediction
costs one pass, not K. Sequences are left-padded with explicit position ids, so the query slots are
always the last K positions.

``ConLAPolicy.from_pretrained(dir)`` loads an export (``vlm/`` in the Hugging Face format, the head,
the action bins) with plain ``transformers``: no Ray, no DeepSpeed.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from conla.models.actions import ACTION_DIMS, ActionBins

POLICY_KIND = "conla-policy"
SPEC_FILE = "policy.json"
HEAD_FILE = "head.pt"
PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
LATENT_TOKENS, LATENT_VOCAB = 4, 8
ACTION_BINS = 256


class PolicyLoadError(ValueError):
    """A folder that is not a ConLA policy export (or is the wrong kind of one)."""


@dataclasses.dataclass
class PolicySpec:
    head: Literal["latent", "action"] = "latent"
    num_tokens: int = LATENT_TOKENS
    vocab: int = LATENT_VOCAB
    prompt: str = PROMPT
    max_prompt_tokens: int = 64
    image_token_id: int = 0
    query_token_id: int = 1
    pad_token_id: int = 0
    bos_token_id: int | None = None
    tokenizer: str = "byt5"  # "byt5" (file-free) or "saved" (the tokenizer files in vlm/)


# ----------------------------------------------------------------------------- the VLM's shape

PRESETS = ("debug", "llava-7b")


def vlm_config(preset: str, image_size: int | None = None):
    """The ``LlavaConfig`` of a named shape. ``llava-7b`` is LLaVA-1.5-7B (Llama-2-7B + CLIP
    ViT-L/14-336 + MLP projector, vocabulary 32064 with ``<image>`` = 32000 as in the HF checkpoint);
    ``debug`` is a random model of ~0.2 M parameters over the ByT5 byte vocabulary."""
    from transformers import ByT5Tokenizer, CLIPVisionConfig, LlamaConfig, LlavaConfig

    if preset == "llava-7b":
        size = image_size or 336
        config = LlavaConfig(image_token_id=32000)
        config.text_config.vocab_size = 32064
        config.vision_config.image_size = size
        config.image_seq_length = (size // config.vision_config.patch_size) ** 2
        return config
    if preset == "debug":
        size = image_size or 64
        tokenizer = ByT5Tokenizer()
        vision = CLIPVisionConfig(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=size,
            patch_size=16,
        )
        text = LlamaConfig(
            vocab_size=len(tokenizer),
            hidden_size=64,
            intermediate_size=128,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            max_position_embeddings=512,
        )
        return LlavaConfig(
            vision_config=vision,
            text_config=text,
            image_token_id=tokenizer.convert_tokens_to_ids("<extra_id_0>"),
            image_seq_length=(size // 16) ** 2,
        )
    raise ValueError(f"unknown policy preset {preset!r}; choose one of {', '.join(PRESETS)}")


def load_tokenizer(source: str | Path):
    """``"byt5"``: the file-free byte tokenizer; otherwise a local folder of tokenizer files."""
    if str(source) == "byt5":
        from transformers import ByT5Tokenizer

        return ByT5Tokenizer()
    from transformers import AutoTokenizer, ByT5Tokenizer

    config = Path(source) / "tokenizer_config.json"
    if config.is_file() and json.loads(config.read_text()).get("tokenizer_class") == "ByT5Tokenizer":
        return ByT5Tokenizer.from_pretrained(str(source), local_files_only=True)  # no fast version
    return AutoTokenizer.from_pretrained(str(source), local_files_only=True)


def _has_tokenizer(folder: Path) -> bool:
    return any(
        (folder / name).exists() for name in ("tokenizer.json", "tokenizer_config.json", "tokenizer.model")
    )


# ----------------------------------------------------------------------------- the policy


class ConLAPolicy(nn.Module):
    def __init__(self, vlm, spec: PolicySpec, tokenizer, bins: ActionBins | None = None):
        super().__init__()
        self.vlm = vlm
        self.spec = spec
        self.tokenizer = tokenizer
        self.bins = bins
        self.head = nn.Linear(vlm.config.text_config.hidden_size, spec.vocab)
        # lm_head (the vocabulary projection) is never used: the policy reads hidden states. (When it
        # is tied to the input embeddings it stays trainable with them.)
        if self.vlm.lm_head.weight is not self.vlm.get_input_embeddings().weight:
            self.vlm.lm_head.requires_grad_(False)

    # ------------------------------------------------------------------ building

    @classmethod
    def build(
        cls,
        preset: str = "debug",
        pretrained: str | None = None,
        image_size: int | None = None,
        prompt: str = PROMPT,
        max_prompt_tokens: int = 64,
        dtype: torch.dtype | None = None,
        num_tokens: int = LATENT_TOKENS,
        vocab: int = LATENT_VOCAB,
    ) -> ConLAPolicy:
        """A policy with a fresh latent head: the VLM from a local pretrained folder, or random in the
        shape of ``preset`` (seed with ``torch.manual_seed`` first for identical copies)."""
        from transformers import LlavaForConditionalGeneration

        if pretrained:
            folder = Path(pretrained)
            if not (folder / "config.json").is_file():
                raise PolicyLoadError(
                    f"{folder}: no config.json; give a local Hugging Face LLaVA checkpoint folder"
                )
            vlm = LlavaForConditionalGeneration.from_pretrained(
                str(folder), dtype=dtype, local_files_only=True
            )
            tokenizer_source = str(folder) if _has_tokenizer(folder) else "byt5"
        else:
            vlm = LlavaForConditionalGeneration(vlm_config(preset, image_size))
            if dtype is not None:
                vlm = vlm.to(dtype)
            tokenizer_source = "byt5"
        tokenizer = load_tokenizer(tokenizer_source)
        pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else (tokenizer.unk_token_id or 0)
        spec = PolicySpec(
            num_tokens=num_tokens,
            vocab=vocab,
            prompt=prompt,
            max_prompt_tokens=max_prompt_tokens,
            image_token_id=int(vlm.config.image_token_id),
            query_token_id=int(tokenizer.eos_token_id if tokenizer.eos_token_id is not None else pad),
            pad_token_id=int(pad),
            bos_token_id=tokenizer.bos_token_id,
            tokenizer="byt5" if tokenizer_source == "byt5" else "saved",
        )
        return cls(vlm, spec, tokenizer)

    def set_action_head(self, bins: ActionBins) -> None:
        """Stage 3: replace the latent head with a fresh action head over ``bins``."""
        self.spec = dataclasses.replace(self.spec, head="action", num_tokens=bins.dims, vocab=bins.bins)
        weight = self.head.weight  # (its shape may be a ZeRO-3 partition: take the width from the config)
        self.head = nn.Linear(self.vlm.config.text_config.hidden_size, bins.bins).to(
            weight.device, weight.dtype
        )
        self.bins = bins

    def freeze_vision(self) -> None:
        self.vlm.model.vision_tower.requires_grad_(False)

    @property
    def vision_tower(self) -> nn.Module:
        return self.vlm.model.vision_tower

    @property
    def language_model(self) -> nn.Module:
        return self.vlm.model.language_model

    @property
    def image_size(self) -> int:
        return int(self.vlm.config.vision_config.image_size)

    # ------------------------------------------------------------------ inputs

    def encode_prompts(self, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Left-padded token ids and attention mask: (B, L) each."""
        spec = self.spec
        head = [spec.bos_token_id] if spec.bos_token_id is not None else []
        head += [spec.image_token_id] * int(self.vlm.config.image_seq_length)
        tail = [spec.query_token_id] * spec.num_tokens
        rows = []
        for text in instructions:
            prompt = spec.prompt.format(instruction=" ".join(str(text).split()))
            ids = self.tokenizer(prompt, add_special_tokens=False)["input_ids"][: spec.max_prompt_tokens]
            rows.append(head + list(ids) + tail)
        length = max(len(r) for r in rows)
        input_ids = torch.full((len(rows), length), spec.pad_token_id, dtype=torch.long)
        mask = torch.zeros((len(rows), length), dtype=torch.long)
        for i, row in enumerate(rows):
            input_ids[i, length - len(row) :] = torch.tensor(row)
            mask[i, length - len(row) :] = 1
        return input_ids, mask

    def pixel_values(self, frames: torch.Tensor | np.ndarray, device=None) -> torch.Tensor:
        """uint8 (B, H, W, 3) frames -> CLIP-normalised (B, 3, S, S) at the vision tower's size, on
        ``device``. The frames go there as uint8 and are resized there (a quarter of the bytes of
        float frames to copy, and the resize runs on the GPU rather than the host's cores)."""
        x = torch.as_tensor(np.asarray(frames) if isinstance(frames, np.ndarray) else frames)
        if device is not None:
            x = x.to(device, non_blocking=True)
        x = x.permute(0, 3, 1, 2).float().div(255.0)
        size = self.image_size
        if x.shape[-2:] != (size, size):
            x = nn.functional.interpolate(
                x, size=(size, size), mode="bilinear", antialias=True, align_corners=False
            )
        mean = torch.tensor(CLIP_MEAN, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(CLIP_STD, device=x.device).view(1, 3, 1, 1)
        return (x - mean) / std

    def inputs(self, frames, instructions: list[str], device=None) -> dict[str, torch.Tensor]:
        device = device or self.head.weight.device
        input_ids, mask = self.encode_prompts(list(instructions))
        dtype = next(self.vision_tower.parameters()).dtype
        return {
            "pixel_values": self.pixel_values(frames, device).to(dtype),
            "input_ids": input_ids.to(device),
            "attention_mask": mask.to(device),
        }

    # ------------------------------------------------------------------ forward and prediction

    def forward(self, pixel_values, input_ids, attention_mask) -> torch.Tensor:
        """Logits (B, K, vocab). For the action head, the gripper slot only has classes 0 and 1."""
        position_ids = (attention_mask.cumsum(-1) - 1).clamp(min=0)
        out = self.vlm.model(
            input_ids=input_ids,
            pixel_values=pixel_values,
            attention_mask=attention_mask,
            position_ids=position_ids,
        )
        hidden = out.last_hidden_state[:, -self.spec.num_tokens :]
        logits = self.head(hidden.to(self.head.weight.dtype))
        if self.spec.head == "action":
            allowed = torch.ones(logits.shape[1:], dtype=torch.bool, device=logits.device)
            allowed[-1, 2:] = False
            logits = logits.masked_fill(~allowed, torch.finfo(logits.dtype).min)
        return logits

    @torch.no_grad()
    def predict_tokens(self, frames, instructions: list[str]) -> np.ndarray:
        was_training = self.training
        self.eval()
        logits = self(**self.inputs(frames, instructions))
        self.train(was_training)
        return logits.argmax(-1).cpu().numpy()

    def predict_actions(self, frames, instructions: list[str]) -> np.ndarray:
        """(B, 7) continuous actions: the predicted bins' centres and the gripper as 0/1."""
        if self.spec.head != "action" or self.bins is None:
            raise ValueError(
                "this policy has a latent action head (a stage-2 export); finetune it with `conla stage3` to predict robot actions"
            )
        return self.bins.decode(self.predict_tokens(frames, instructions))

    def predict_action(self, image, instruction: str) -> np.ndarray:
        """One RGB image (H, W, 3, uint8) and an instruction -> the 7-D action as float64."""
        frame = np.asarray(image)
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"image must be (H, W, 3) RGB, got shape {frame.shape}")
        if frame.dtype != np.uint8:
            frame = np.clip(frame, 0, 255).astype(np.uint8)
        return self.predict_actions(frame[None], [instruction])[0]

    # ------------------------------------------------------------------ export

    def save_pretrained(self, folder: str | Path, info: dict[str, Any] | None = None) -> Path:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.vlm.save_pretrained(str(folder / "vlm"))
        if self.spec.tokenizer == "saved":
            self.tokenizer.save_pretrained(str(folder / "vlm"))
        torch.save({k: v.detach().cpu() for k, v in self.head.state_dict().items()}, folder / HEAD_FILE)
        if self.bins is not None:
            self.bins.save(folder)
        payload = {"kind": POLICY_KIND, "spec": dataclasses.asdict(self.spec), "info": info or {}}
        (folder / SPEC_FILE).write_text(json.dumps(payload, indent=2))
        return folder

    @classmethod
    def from_pretrained(
        cls, folder: str | Path, device: str | torch.device = "cpu", dtype: torch.dtype | None = None
    ) -> ConLAPolicy:
        from transformers import LlavaForConditionalGeneration

        spec_file = Path(folder) / SPEC_FILE
        payload = read_policy_spec(folder)
        spec = PolicySpec(**payload["spec"])
        vlm = LlavaForConditionalGeneration.from_pretrained(
            str(Path(folder) / "vlm"), dtype=dtype, local_files_only=True
        )
        tokenizer = load_tokenizer("byt5" if spec.tokenizer == "byt5" else Path(folder) / "vlm")
        bins = ActionBins.load(folder) if spec.head == "action" else None
        policy = cls(vlm, spec, tokenizer, bins)
        head = torch.load(Path(folder) / HEAD_FILE, map_location="cpu", weights_only=True)
        try:
            policy.head.load_state_dict(head)
        except RuntimeError as err:
            raise PolicyLoadError(f"{spec_file}: the head does not match its spec ({err})") from None
        return policy.to(device).eval()


def read_policy_spec(folder: str | Path) -> dict[str, Any]:
    """The export's ``policy.json``, or a PolicyLoadError that says what the folder is instead."""
    folder = Path(folder)
    spec_file = folder / SPEC_FILE
    if not spec_file.is_file():
        if (folder / "export.json").is_file():
            raise PolicyLoadError(
                f"{folder} is a stage-1 latent action model export, not a policy; give a stage-2 or stage-3 export"
            )
        raise PolicyLoadError(
            f"{folder}: no {SPEC_FILE}; give the export/ folder of `conla stage2` or `conla stage3`"
        )
    try:
        payload = json.loads(spec_file.read_text())
    except json.JSONDecodeError as err:
        raise PolicyLoadError(f"{spec_file}: not valid JSON ({err})") from None
    if payload.get("kind") != POLICY_KIND:
        raise PolicyLoadError(f"{spec_file}: kind {payload.get('kind')!r}, expected {POLICY_KIND!r}")
    return payload


def count_parameters(module: nn.Module) -> dict[str, int]:
    """Parameter counts by part (works on the meta device: counts shapes, not storage)."""
    seen: set[int] = set()

    def count(m: nn.Module) -> int:
        total = 0
        for p in m.parameters():
            if id(p) not in seen:
                seen.add(id(p))
                total += p.numel()
        return total

    if isinstance(module, ConLAPolicy):
        parts = {
            "vision_tower": count(module.vision_tower),
            "projector": count(module.vlm.model.multi_modal_projector),
            "language_model": count(module.language_model),
            "lm_head": count(module.vlm.lm_head),
            "policy_head": count(module.head),
        }
        parts["total"] = sum(parts.values())
        return parts
    return {"total": count(module)}


__all__ = [
    "ACTION_BINS",
    "ACTION_DIMS",
    "ConLAPolicy",
    "LATENT_TOKENS",
    "LATENT_VOCAB",
    "PolicyLoadError",
    "PolicySpec",
    "count_parameters",
    "read_policy_spec",
    "vlm_config",
]
