"""Official QCNet checkpoints as this project's `qcnet` weights (`sp-train import-checkpoint --format qcnet`).

Two layouts are read:
- the official LightningModule's (ZikangZhou/QCNet predictors/qcnet.py: `encoder.map_encoder.*`,
  `encoder.agent_encoder.*`, `decoder.*`), which the released SmartPretrain fine-tuned checkpoints
  (QCNet-p_*-f.ckpt, trained by its train_qcnet.py with the same module) share;
- the released SmartPretrain pre-training checkpoints (QCNet-p_*.ckpt, predictors/qcnet_ssl.py: the online and
  the momentum `Branch`, each an encoder + the SSL decoder + a projector, under `branch.*` / `momentum_branch.*`,
  beside the contrastive and reconstruction heads). As the released fine-tuning (train_qcnet.py) does, the
  momentum branch's encoder is taken and its type embeddings are cut to the official AV2 rows (the pre-training
  vocabulary spans its datasets). Only the encoder comes over: the released fine-tuning also copies the SSL
  decoder's proposal layers into the decoder where names match; here, as in every fine-tuning of this project,
  the decoder starts fresh.

Names: the leading `encoder.` goes; in the decoder `{kind}_{stage}_attn_layers` → `{stage}.{kind}_layers`
(kind t2m / pl2m / a2m, stage propose / refine), `m2m_{stage}_attn_layer` → `{stage}.m2m_layer`,
`r_{t2m,pl2m,a2m}_emb` → `relative.r_*_emb`, `to_*.mlp.` → `to_*.`. Every other name (attention layers,
Fourier embeddings, GRU, embeddings) is the official one, and under parity=official every shape is too
(vocabulary.py for the embedding rows).
"""

from __future__ import annotations

import re

from smartpretrain.train.backbones.official import OfficialCheckpoint, StateDict
from smartpretrain.train.backbones.qcnet.polygons import NUM_POLYGON_TYPES, NUM_SIDES
from smartpretrain.train.backbones.qcnet.vocabulary import OFFICIAL

SSL_BRANCH = "momentum_branch."  # the released fine-tuning's choice of the two branches
# Embedding tables of the released pre-training vocabulary → the official AV2 rows (train_qcnet.py).
SSL_TABLE_ROWS = {"map_encoder.type_pt_emb.weight": OFFICIAL.num_point_types,
                  "map_encoder.side_pt_emb.weight": NUM_SIDES,
                  "map_encoder.type_pl_emb.weight": NUM_POLYGON_TYPES,
                  "agent_encoder.type_a_emb.weight": OFFICIAL.num_agent_types}

_DECODER_RULES = (
    (re.compile(r"(t2m|pl2m|a2m)_(propose|refine)_attn_layers\.(.+)"), lambda m: f"{m[2]}.{m[1]}_layers.{m[3]}"),
    (re.compile(r"m2m_(propose|refine)_attn_layer\.(.+)"), lambda m: f"{m[1]}.m2m_layer.{m[2]}"),
    (re.compile(r"(r_(?:t2m|pl2m|a2m)_emb\..+)"), lambda m: f"relative.{m[1]}"),
    (re.compile(r"(to_\w+)\.mlp\.(.+)"), lambda m: f"{m[1]}.{m[2]}"),
)


def project_name(name: str) -> str:
    """An official QCNet state-dict name → this project's (names of neither module come back unchanged)."""
    if name.startswith("encoder."):
        return name[len("encoder."):]
    if not name.startswith("decoder."):
        return name
    rest = name[len("decoder."):]
    for pattern, rename in _DECODER_RULES:
        match = pattern.fullmatch(rest)
        if match:
            return f"decoder.{rename(match)}"
    return name


def _released_pretraining(state: StateDict) -> StateDict:
    """The momentum branch's encoder of a released SmartPretrain pre-training checkpoint (module doc)."""
    out: StateDict = {}
    prefix = SSL_BRANCH + "encoder."
    for name, value in state.items():
        if name.startswith(prefix):
            mine = name[len(prefix):]
            rows = SSL_TABLE_ROWS.get(mine)
            out[mine] = value[:rows] if rows is not None else value
    return out


def to_project(state: StateDict) -> StateDict:
    """Official (or released SmartPretrain) QCNet weights under this project's names (module doc)."""
    if any(name.startswith(SSL_BRANCH) for name in state):
        return _released_pretraining(state)
    return {project_name(name): value for name, value in state.items()}


OFFICIAL_CHECKPOINT = OfficialCheckpoint(
    family="qcnet", preset="qcnet", to_project=to_project,
    description="ZikangZhou/QCNet's Lightning checkpoints (AV2, e.g. QCNet_AV2.ckpt), the released SmartPretrain "
                "QCNet checkpoints (fine-tuned QCNet-p_*-f.ckpt: the whole model; pre-trained QCNet-p_*.ckpt: the "
                "momentum encoder), or their bare state dicts")
