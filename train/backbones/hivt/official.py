"""Official HiVT checkpoints as this project's `hivt64` / `hivt128` weights (`sp-train import-checkpoint --format
hivt`): the official LightningModule's state dict (ZikangZhou/HiVT models/hivt.py: `local_encoder.*`,
`global_interactor.*`, `decoder.*`) under this project's names. The shapes are the official ones under either parity
mode (model.py); the temporal encoder's causal mask, a buffer there, is a constant here and is dropped.
"""

from __future__ import annotations

from smartpretrain.train.backbones.official import OfficialCheckpoint, StateDict

# official name fragment -> ours (applied in order; the decoder's names are the same on both sides)
RENAMES = (
    ("local_encoder.aa_encoder.center_embed.embed.", "local_encoder.aa_encoder.center_embed.net."),
    ("temporal_encoder.transformer_encoder.layers.", "temporal_encoder.layers."),
    ("temporal_encoder.transformer_encoder.norm.", "temporal_encoder.norm."),
    ("global_interactor.global_interactor_layers.", "global_interactor.layers."),
    ("global_interactor.multihead_proj.", "decoder.multihead_proj."),  # ours: in the decoder, encode stays [N, D]
)
EMBEDDINGS = ("nbr_embed.", "lane_embed.", "rel_embed.")  # MultipleInputEmbedding: module_list/aggr_embed
DROPPED = ("temporal_encoder.attn_mask",)


def project_name(name: str) -> str | None:
    """The official state-dict name → this project's HiVT name (None: a buffer this project does not keep)."""
    if name.endswith(DROPPED):
        return None
    for old, new in RENAMES:
        name = name.replace(old, new)
    for embedding in EMBEDDINGS:
        name = name.replace(f"{embedding}module_list.", f"{embedding}inputs.")
        name = name.replace(f"{embedding}aggr_embed.", f"{embedding}head.")
    return name


def to_project(state: StateDict) -> StateDict:
    return {new: value for name, value in state.items() if (new := project_name(name)) is not None}


OFFICIAL_CHECKPOINT = OfficialCheckpoint(
    family="hivt", preset="hivt64", to_project=to_project,
    description="ZikangZhou/HiVT's Lightning checkpoints (AV1; HiVT-64, or HiVT-128 with --model hivt128) or their "
                "bare state dicts")
