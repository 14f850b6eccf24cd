"""The policy of stages 2 and 3: a LLaVA-style vision-language model with a linear head.

The input is ``O_t`` and the instruction in a fixed prompt; the output is ``K`` tokens read off the
language model's last hidden states at ``K`` slots that end the sequence::

    [bos] <image> x S  "In: What action should the robot take to {instruction}?\\nOut:"  <slot> x K

Stage 2 puts a latent action head on it (vocabulary 8, K = 4: the stage-1 codes); stage 3 replaces it
with an action head (K = 7: 256 bins for each continuous dimension, 2 classes for the gripper).
Sequences are left-padded with explicit position ids, so the slots are always the last K positions.

Two decodings (``PolicySpec.decoding``):

- ``autoregressive`` (the default; LAPA's): the slots hold ``[start, e(tok_0), ..., e(tok_{K-2})]``
  and the hidden state at slot k predicts token k, so token k sees the value of tokens < k. ``start``
  is a learned embedding (``start_embedding``); ``e`` is a learned table (``token_embedding``) with
  one row per (position, value): token t at position j is row ``j * vocab + t`` (an offset scheme: bin
  t of the x delta and bin t of the yaw delta are different inputs; the last token is never fed back,
  so the gripper needs no rows). Training feeds the ground-truth tokens (teacher forcing: one pass,
  the causal mask keeps slot k from seeing token k); inference is greedy, one new position a step
  over the language model's KV cache (``decode``): one pass over the prompt, then K - 1 one-token steps.
- ``parallel``: K identical query slots (the tokenizer's EOS embedding) read in one pass; slot k sees
  slots < k, but they carry no token values. Cheaper (one pass), not LAPA's.

``ConLAPolicy.from_pretrained(dir)`` loads an export (``vlm/`` in the Hugging Face format, the head and
the fed-back embeddings in ``head.safetensors`` and ``feedback.safetensors``, checked key by key and
shape by shape against the model ``policy.json`` describes, the action bins) with plain
``transformers``: no Ray, no DeepSpeed. An export written before ``decoding`` was recorded loads as
``parallel``: that is how it was trained; one written before safetensors (``head.pt``, ``feedback.pt``)
loads with ``weights_only``.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from conla.models.actions import ACTION_DIMS, ActionBins
from conla.models.io import ExportError, load_state, read_tensors

POLICY_KIND = "conla-policy"
SPEC_FILE = "policy.json"
HEAD_FILE = "head.safetensors"
FEEDBACK_FILE = "feedback.safetensors"  # the autoregressive decoding's start and token embeddings
# The same weights as written before safetensors (torch.save): still read, no longer written.
LEGACY_FILES = {HEAD_FILE: "head.pt", FEEDBACK_FILE: "feedback.pt"}
PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
LATENT_TOKENS, LATENT_VOCAB = 4, 8
DECODINGS = ("autoregressive", "parallel")
Decoding = Literal["autoregressive", "parallel"]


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
    decoding: Decoding = "autoregressive"

    def __post_init__(self) -> None:
        check_decoding(self.decoding)


def check_decoding(value: str, key: str = "decoding") -> str:
    """``value`` if it names a decoding, else a ValueError that names ``key`` and the choices."""
    if value not in DECODINGS:
        raise ValueError(
            f"{key}: must be 'autoregressive' (LAPA's: each token fed back, the default) or 'parallel' "
            f"(all slots in one pass), got {value!r}"
        )
    return value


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
        if spec.decoding == "autoregressive":
            self._add_feedback()
        # lm_head (the vocabulary projection) is never used: the policy reads hidden states. (When it
        # is tied to the input embeddings it stays trainable with them.)
        if self.vlm.lm_head.weight is not self.vlm.get_input_embeddings().weight:
            self.vlm.lm_head.requires_grad_(False)

    @property
    def hidden_size(self) -> int:
        # From the config, not a weight's shape: under ZeRO-3 a weight may be a partition.
        return int(self.vlm.config.text_config.hidden_size)

    def _add_feedback(self) -> None:
        """Fresh start and fed-back token embeddings, on the head's device and dtype."""
        weight = self.head.weight
        self.start_embedding = nn.Embedding(1, self.hidden_size).to(weight.device, weight.dtype)
        self._init_embedding(self.start_embedding)
        self.token_embedding = self._token_table(self.spec.num_tokens, self.spec.vocab).to(
            weight.device, weight.dtype
        )

    def _token_table(self, num_tokens: int, vocab: int) -> nn.Embedding:
        """The fed-back tokens' embeddings: one row per (position, value) of tokens 0..K-2 (the last
        token is never fed back). At least one row, so a K = 1 head still has a table to save."""
        table = nn.Embedding(max(1, (num_tokens - 1) * vocab), self.hidden_size)
        self._init_embedding(table)
        return table

    def _init_embedding(self, table: nn.Embedding) -> None:
        # The language model's own initialisation scale, so a fresh row looks like a token embedding.
        std = float(getattr(self.vlm.config.text_config, "initializer_range", 0.02))
        with torch.no_grad():
            table.weight.normal_(0.0, std)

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
        decoding: Decoding = "autoregressive",
    ) -> ConLAPolicy:
        """A policy with a fresh latent head: the VLM from a local pretrained folder, or random in the
        shape of ``preset`` (seed with ``torch.manual_seed`` first for identical copies)."""
        check_decoding(decoding)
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
            decoding=decoding,
        )
        return cls(vlm, spec, tokenizer)

    def set_action_head(self, bins: ActionBins) -> None:
        """Stage 3: replace the latent head with a fresh action head over ``bins`` (and, decoding
        autoregressively, a fresh table of fed-back tokens; the learned start embedding is kept)."""
        self.spec = dataclasses.replace(self.spec, head="action", num_tokens=bins.dims, vocab=bins.bins)
        weight = self.head.weight
        self.head = nn.Linear(self.hidden_size, bins.bins).to(weight.device, weight.dtype)
        if self.spec.decoding == "autoregressive":
            self.token_embedding = self._token_table(bins.dims, bins.bins).to(weight.device, weight.dtype)
        self.bins = bins

    def set_decoding(self, decoding: Decoding) -> None:
        """Switch the decoding: to ``autoregressive`` adds fresh start and token embeddings (seed with
        ``torch.manual_seed`` for identical copies), to ``parallel`` drops them."""
        check_decoding(decoding)
        if decoding == self.spec.decoding:
            return
        self.spec = dataclasses.replace(self.spec, decoding=decoding)
        if decoding == "autoregressive":
            self._add_feedback()
        else:
            del self.start_embedding, self.token_embedding

    def feedback_modules(self) -> dict[str, nn.Module]:
        """The modules only the autoregressive decoding has (empty for ``parallel``)."""
        if self.spec.decoding != "autoregressive":
            return {}
        return {"start_embedding": self.start_embedding, "token_embedding": self.token_embedding}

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
        float frames to copy, and the resize runs on the GPU rather than the host's cores). A list of
        (H, W, 3) images of different sizes is resized image by image."""
        if isinstance(frames, list | tuple):
            return torch.cat([self.pixel_values(np.asarray(f)[None], device) for f in frames])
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

    def forward(self, pixel_values, input_ids, attention_mask, targets=None) -> torch.Tensor:
        """Logits (B, K, vocab). Autoregressive: with ``targets`` (B, K) the teacher-forced logits
        (one pass; training), without them the logits of the greedy decoding (``decode``). Parallel:
        one pass over the query slots, ``targets`` unused. For the action head, the gripper slot only
        has classes 0 and 1."""
        if self.spec.decoding == "parallel":
            hidden = self._run_vlm(pixel_values, attention_mask, input_ids=input_ids)
            return self._logits(hidden[:, -self.spec.num_tokens :], 0)
        if targets is None:
            return self.decode(pixel_values, input_ids, attention_mask)[1]
        return self._teacher_forced(pixel_values, input_ids, attention_mask, targets)

    def _run_vlm(self, pixel_values, attention_mask, input_ids=None, inputs_embeds=None, cache=None):
        """The language model's last hidden states over the whole (left-padded) sequence."""
        position_ids = (attention_mask.cumsum(-1) - 1).clamp(min=0)
        out = self.vlm.model(
            input_ids=input_ids,
            inputs_embeds=inputs_embeds,
            pixel_values=pixel_values,
            attention_mask=attention_mask,
            position_ids=position_ids,
            **self._cache_kwargs(cache),
        )
        return out.last_hidden_state

    def _cache_kwargs(self, cache) -> dict[str, Any]:
        """``use_cache`` and the cache under the name this transformers version gives it (``cache``
        from 5.27 on, ``past_key_values`` before)."""
        if cache is None:
            return {"use_cache": False}  # training and the parallel pass build no cache
        return {"use_cache": True, _cache_argument(type(self.language_model)): cache}

    def _logits(self, hidden: torch.Tensor, first: int) -> torch.Tensor:
        """The head over the hidden states of slots ``first .. first + n - 1``; the gripper slot of the
        action head (the last) is limited to its 2 classes."""
        logits = self.head(hidden.to(self.head.weight.dtype))
        if self.spec.head == "action":
            gripper = self.spec.num_tokens - 1 - first  # its index in this run of slots
            if 0 <= gripper < logits.shape[1]:
                allowed = torch.ones(logits.shape[1:], dtype=torch.bool, device=logits.device)
                allowed[gripper, 2:] = False
                logits = logits.masked_fill(~allowed, torch.finfo(logits.dtype).min)
        return logits

    def _feedback(self, tokens: torch.Tensor, first: int, dtype: torch.dtype) -> torch.Tensor:
        """Embeddings (B, n, H) of tokens (B, n) that sit at positions ``first .. first + n - 1``."""
        positions = torch.arange(first, first + tokens.shape[1], device=tokens.device)
        return self.token_embedding(tokens + positions * self.spec.vocab).to(dtype)

    def _start(self, batch: int, device, dtype: torch.dtype) -> torch.Tensor:
        # Through the module's forward (not .weight): ZeRO-3 gathers a partitioned weight on that call.
        index = torch.zeros((batch, 1), dtype=torch.long, device=device)
        return self.start_embedding(index).to(dtype)

    def _teacher_forced(self, pixel_values, input_ids, attention_mask, targets) -> torch.Tensor:
        """One pass with the slots ``[start, e(t_0), ..., e(t_{K-2})]``: the same shape on every rank
        and every step, as ZeRO-3 needs."""
        k = self.spec.num_tokens
        embeds = self.vlm.get_input_embeddings()(input_ids[:, :-k])
        slots = [self._start(len(input_ids), embeds.device, embeds.dtype)]
        if k > 1:
            slots.append(self._feedback(targets[:, : k - 1].to(embeds.device), 0, embeds.dtype))
        embeds = torch.cat([embeds, *slots], dim=1)
        hidden = self._run_vlm(pixel_values, attention_mask, inputs_embeds=embeds)
        return self._logits(hidden[:, -k:], 0)

    def decode(
        self, pixel_values, input_ids, attention_mask, use_cache: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Greedy decoding: the tokens (B, K) and their logits (B, K, vocab). The one decoding path of
        ``predict_tokens``, ``predict_action`` and the Serve endpoint. Autoregressive with the cache:
        one pass over the prompt and the start slot, then one position a step over the KV cache.
        ``use_cache=False`` reruns the whole sequence each step (a reference for the cached path)."""
        if self.spec.decoding == "parallel":
            logits = self(pixel_values, input_ids, attention_mask)
            return logits.argmax(-1), logits
        k = self.spec.num_tokens
        batch = len(input_ids)
        if not use_cache:
            tokens = torch.zeros((batch, k), dtype=torch.long, device=input_ids.device)
            for i in range(k):
                # Causal: the logits of slot i see only tokens < i, all decoded by now.
                logits = self._teacher_forced(pixel_values, input_ids, attention_mask, tokens.clone())
                tokens[:, i] = logits[:, i].argmax(-1)
            return tokens, logits
        from transformers import DynamicCache

        # The prompt and the start slot: the query slots after the first are not part of the sequence.
        prompt = input_ids[:, : input_ids.shape[1] - (k - 1)]
        mask = attention_mask[:, : prompt.shape[1]]
        embeds = self.vlm.get_input_embeddings()(prompt[:, :-1])
        embeds = torch.cat([embeds, self._start(batch, embeds.device, embeds.dtype)], dim=1)
        cache = DynamicCache(config=self.language_model.config)  # filled in place by every call
        hidden = self._run_vlm(pixel_values, mask, inputs_embeds=embeds, cache=cache)
        step = self._logits(hidden[:, -1:], 0)
        tokens, logits = [step.argmax(-1)], [step]
        position = mask.sum(-1, keepdim=True)  # the next slot's position id (left padding uncounted)
        for i in range(1, k):
            mask = torch.cat([mask, mask.new_ones((batch, 1))], dim=1)
            out = self.language_model(
                inputs_embeds=self._feedback(tokens[-1], i - 1, embeds.dtype),
                attention_mask=mask,
                position_ids=position,
                **self._cache_kwargs(cache),
            )
            step = self._logits(out.last_hidden_state, i)
            tokens.append(step.argmax(-1))
            logits.append(step)
            position = position + 1
        return torch.cat(tokens, dim=1), torch.cat(logits, dim=1)

    @torch.no_grad()
    def predict_tokens(self, frames, instructions: list[str]) -> np.ndarray:
        """(B, K) int64 tokens, greedy (``decode``)."""
        was_training = self.training
        self.eval()
        try:
            tokens, _ = self.decode(**self.inputs(frames, instructions))
        finally:
            self.train(was_training)
        return tokens.cpu().numpy()

    def predict_actions(self, frames, instructions: list[str]) -> np.ndarray:
        """(B, 7) continuous actions: the predicted bins' centres and the gripper as 0/1, in one
        forward. ``frames``: a uint8 (B, H, W, 3) array, or a list of B RGB images (H, W, 3) of any
        sizes (each resized to the model's input alone, as ``predict_action`` resizes it). Row i is
        ``predict_action(frames[i], instructions[i])``: the prompts are left-padded and masked, so a
        sample's tokens do not depend on the others in its batch (the Serve endpoint's batches)."""
        if self.spec.head != "action" or self.bins is None:
            raise ValueError(
                "this policy has a latent action head (a stage-2 export); finetune it with `conla stage3` to predict robot actions"
            )
        if isinstance(frames, list | tuple):
            if len(frames) != len(instructions):
                raise ValueError(f"{len(frames)} images and {len(instructions)} instructions")
            images = [as_rgb_frame(f) for f in frames]
            frames = np.stack(images) if len({f.shape for f in images}) == 1 else images
        return self.bins.decode(self.predict_tokens(frames, instructions))

    def predict_action(self, image, instruction: str) -> np.ndarray:
        """One RGB image (H, W, 3, uint8) and an instruction -> the 7-D action as float64."""
        return self.predict_actions(as_rgb_frame(image)[None], [instruction])[0]

    # ------------------------------------------------------------------ export

    def save_pretrained(self, folder: str | Path, info: dict[str, Any] | None = None) -> Path:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.vlm.save_pretrained(str(folder / "vlm"))
        if self.spec.tokenizer == "saved":
            self.tokenizer.save_pretrained(str(folder / "vlm"))
        _save_weights(self.head.state_dict(), folder / HEAD_FILE)
        feedback = self.feedback_modules()
        if feedback:
            _save_weights(nn.ModuleDict(feedback).state_dict(), folder / FEEDBACK_FILE)
        else:
            (folder / FEEDBACK_FILE).unlink(missing_ok=True)  # a re-export as parallel: no stale table
        for legacy in LEGACY_FILES.values():  # an earlier export into this folder: no stale weights
            (folder / legacy).unlink(missing_ok=True)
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
        fields = {f.name for f in dataclasses.fields(PolicySpec)}
        unknown = sorted(set(payload["spec"]) - fields)
        if unknown:
            raise PolicyLoadError(
                f"{spec_file}: unknown spec keys {unknown}; it was written by a newer conla, upgrade to load it"
            )
        try:
            # An export from before `decoding` was recorded was trained with the parallel query slots.
            spec = PolicySpec(**{"decoding": "parallel", **payload["spec"]})
        except ValueError as err:
            raise PolicyLoadError(f"{spec_file}: spec.{err}") from None
        vlm = LlavaForConditionalGeneration.from_pretrained(
            str(Path(folder) / "vlm"), dtype=dtype, local_files_only=True
        )
        tokenizer = load_tokenizer("byt5" if spec.tokenizer == "byt5" else Path(folder) / "vlm")
        bins = ActionBins.load(folder) if spec.head == "action" else None
        policy = cls(vlm, spec, tokenizer, bins)
        head_file = export_file(folder, HEAD_FILE)
        if not head_file.is_file():
            raise PolicyLoadError(f"{head_file}: missing (the weights of the head); export the policy again")
        _load_weights(policy.head, head_file)
        if spec.decoding == "autoregressive":
            feedback_file = export_file(folder, FEEDBACK_FILE)
            if not feedback_file.is_file():
                raise PolicyLoadError(
                    f"{feedback_file}: missing; the spec says decoding 'autoregressive', which needs the "
                    "fed-back token embeddings: export the policy again"
                )
            _load_weights(nn.ModuleDict(policy.feedback_modules()), feedback_file)
        return policy.to(device).eval()


def as_rgb_frame(image) -> np.ndarray:
    """An (H, W, 3) RGB image as uint8 (other dtypes clipped to 0-255), or a ValueError."""
    frame = np.asarray(image)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {frame.shape}")
    if frame.dtype != np.uint8:
        frame = np.clip(frame, 0, 255).astype(np.uint8)
    return frame


def export_file(folder: str | Path, name: str) -> Path:
    """The file ``name`` of an export, or the ``.pt`` one an export written before safetensors has in
    its place (``LEGACY_FILES``); the new name when neither is there."""
    path = Path(folder) / name
    legacy = Path(folder) / LEGACY_FILES.get(name, name)
    return legacy if not path.is_file() and legacy.is_file() else path


def _save_weights(state: dict[str, torch.Tensor], file: Path) -> None:
    save_file(
        {k: v.detach().cpu().contiguous() for k, v in state.items()}, file, metadata={"kind": POLICY_KIND}
    )


def _load_weights(module: nn.Module, file: Path) -> None:
    """``file``'s weights into ``module``, once every key and shape matches what the spec built."""
    try:
        load_state(module, read_tensors(file), file, SPEC_FILE)
    except ExportError as err:
        raise PolicyLoadError(str(err)) from None


@functools.cache
def _cache_argument(language_model: type) -> str:
    params = inspect.signature(language_model.forward).parameters
    return "cache" if "cache" in params else "past_key_values"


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
        feedback = module.feedback_modules()
        if feedback:  # the autoregressive decoding's start and fed-back token embeddings
            parts["feedback_embeddings"] = sum(count(m) for m in feedback.values())
        parts["total"] = sum(parts.values())
        return parts
    return {"total": count(module)}


__all__ = [
    "ACTION_DIMS",
    "ConLAPolicy",
    "DECODINGS",
    "FEEDBACK_FILE",
    "HEAD_FILE",
    "LATENT_TOKENS",
    "LATENT_VOCAB",
    "PolicyLoadError",
    "PolicySpec",
    "count_parameters",
    "export_file",
    "read_policy_spec",
    "vlm_config",
]
