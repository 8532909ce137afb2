"""GP model checkpoints (DESIGN §3, §7 gp): tensors + JSON metadata + a SHA-256 over both.

On disk: `torch.save` of a plain dict {"format": str, "tensors": {name: Tensor}, "meta_json": str,
"sha256": str}, read back with `torch.load(..., weights_only=True)` (no pickled code runs). Any
nested state (model state_dict, optimiser state, RNG state) is split into flat named tensors and a
JSON skeleton whose tensor leaves read {"__tensor__": name}. The SHA-256 covers every tensor's name,
dtype, shape and bytes and the metadata JSON, so a flipped bit anywhere is refused with ModelError;
a truncated file fails to unpickle and is refused the same way. Writes are atomic (tmp + rename).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch

from common.errors import ModelError

FORMAT = "hyloc.gp.checkpoint/1"
_TENSOR = "__tensor__"


def split_tensors(obj: Any, prefix: str, out: dict[str, torch.Tensor]) -> Any:
    """Nested dicts/lists of tensors and JSON values -> JSON skeleton; tensors land in `out` by path."""
    if isinstance(obj, torch.Tensor):
        out[prefix] = obj.detach().cpu().contiguous()
        return {_TENSOR: prefix}
    if isinstance(obj, dict):
        return {"__dict__": [[k, split_tensors(v, f"{prefix}/{k}", out)] for k, v in obj.items()]}
    if isinstance(obj, list | tuple):
        return [split_tensors(v, f"{prefix}/{i}", out) for i, v in enumerate(obj)]
    return obj


def join_tensors(skel: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """Inverse of split_tensors (dict keys keep their type: optimiser states are keyed by int)."""
    if isinstance(skel, dict) and _TENSOR in skel:
        return tensors[skel[_TENSOR]]
    if isinstance(skel, dict) and "__dict__" in skel:
        return {k: join_tensors(v, tensors) for k, v in skel["__dict__"]}
    if isinstance(skel, list):
        return [join_tensors(v, tensors) for v in skel]
    return skel


def digest(tensors: dict[str, torch.Tensor], meta_json: str) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name]
        h.update(json.dumps([name, str(t.dtype), list(t.shape)]).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.view(torch.int16).numpy().tobytes())
    h.update(meta_json.encode())
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike[str], meta: dict[str, Any], state: dict[str, Any]) -> str:
    """Write meta (JSON values) and state (nested tensors) atomically; returns the SHA-256."""
    p = Path(path)
    tensors: dict[str, torch.Tensor] = {}
    skel = split_tensors(state, "state", tensors)
    meta_json = json.dumps({"meta": meta, "state": skel}, sort_keys=True)
    sha = digest(tensors, meta_json)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    torch.save({"format": FORMAT, "tensors": tensors, "meta_json": meta_json, "sha256": sha}, tmp)
    os.replace(tmp, p)
    return sha


def load_checkpoint(path: str | os.PathLike[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(meta, state) of a checkpoint; ModelError naming the file when missing, corrupt or tampered."""
    p = Path(path)
    if not p.is_file():
        raise ModelError(f"{p}: GP model file not found")
    try:
        raw = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated / not a torch file / a pickle with code in it: all refused alike
        raise ModelError(f"{p}: not a readable GP checkpoint (expected {FORMAT}, torch.load said: "
                         f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from e
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        found = raw.get("format") if isinstance(raw, dict) else type(raw).__name__
        raise ModelError(f"{p}: expected checkpoint format {FORMAT}, found {found!r}")
    tensors, meta_json, sha = raw.get("tensors"), raw.get("meta_json"), raw.get("sha256")
    if not isinstance(tensors, dict) or not isinstance(meta_json, str) or not isinstance(sha, str):
        raise ModelError(f"{p}: expected tensors, meta_json and sha256 entries, found {sorted(raw)}")
    not_tensors = sorted(str(k) for k, v in tensors.items()
                         if not isinstance(k, str) or not isinstance(v, torch.Tensor))
    if not_tensors:
        raise ModelError(f"{p}: expected tensors named by strings, found other entries {not_tensors[:5]}")
    actual = digest(tensors, meta_json)
    if actual != sha:
        raise ModelError(f"{p}: SHA-256 mismatch (expected {sha} as recorded, found {actual}): "
                         "the file was modified or damaged")
    # a matching checksum proves integrity, not authorship: a file re-hashed after tampering must still
    # have the structure save_checkpoint writes, or it is refused here rather than failing deep in a caller
    try:
        doc = json.loads(meta_json)
    except (json.JSONDecodeError, RecursionError) as e:
        raise ModelError(f"{p}: meta_json is not JSON ({type(e).__name__}: {e})") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("meta"), dict) or "state" not in doc:
        found = {k: type(v).__name__ for k, v in doc.items()} if isinstance(doc, dict) else type(doc).__name__
        raise ModelError(f"{p}: meta_json: expected an object with a 'meta' object and a 'state' skeleton, "
                         f"found {found}")
    try:
        state = join_tensors(doc["state"], tensors)
    except (KeyError, TypeError, ValueError, RecursionError) as e:
        raise ModelError(f"{p}: the state skeleton does not match the tensors ({type(e).__name__}: {e})") from e
    if not isinstance(state, dict):
        raise ModelError(f"{p}: expected the state to be an object of named tensors, found {type(state).__name__}")
    return doc["meta"], state
