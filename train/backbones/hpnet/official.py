"""The official HPNet checkpoints (github.com/XiaolongTang23/HPNet, HPNet-Argoverse) as this project's weights.

The official LightningModule (model/HPNet.py) holds the network as two attributes, `MapEncoder` and `Backbone`, so
its checkpoints' `state_dict` names are `MapEncoder.<...>` and `Backbone.<...>` (the loss and metric modules hold
no tensors). Under `parity=official` this project's modules have exactly the official shapes (4,069,881
parameters for the AV1 configuration, preset `hpnet`), and every official tensor maps to one of ours by name
alone: the module names below, `mlp.` dropped inside the two-layer MLPs, and the attention blocks' norms renamed.
"""

from __future__ import annotations

from smartpretrain.train.backbones.official import OfficialCheckpoint, StateDict

# official module prefix -> ours (longest prefix first where one contains another)
MODULES = (
    ("MapEncoder.c_emb_layer.", "map_encoder.segment_embed."),
    ("MapEncoder.l_emb_layer.", "map_encoder.lane_embed."),
    ("MapEncoder.c2l_emb_layer.", "map_encoder.segment_edge_embed."),
    ("MapEncoder.l2l_emb_layer.", "map_encoder.lane_edge_embed."),
    ("MapEncoder.c2l_attn_layer.", "map_encoder.segment_attn."),
    ("MapEncoder.l2l_attn_layer.", "map_encoder.lane_attn."),
    ("Backbone.mode_tokens.", "mode_tokens."),
    ("Backbone.a_emb_layer.", "motion_embed."),
    ("Backbone.l2m_emb_layer.", "lane_relation_embed."),
    ("Backbone.t2m_emb_layer.", "track_relation_embed."),
    ("Backbone.m2m_h_emb_layer.", "history_relation_embed."),
    ("Backbone.m2m_a_emb_layer.", "agent_relation_embed."),
    ("Backbone.m2m_s_emb_layer.", "mode_relation_embed."),
    ("Backbone.l2m_attn_layer.", "proposal_context.lane_attn."),
    ("Backbone.t2m_attn_layer.", "proposal_context.track_attn."),
    ("Backbone.m2m_a_attn_layers.", "proposal_attention.agent_layers."),
    ("Backbone.m2m_h_attn_layers.", "proposal_attention.history_layers."),
    ("Backbone.m2m_s_attn_layers.", "proposal_attention.mode_layers."),
    ("Backbone.traj_propose.", "proposal_head."),
    ("Backbone.proposal_to_anchor.", "anchor_embed."),
    ("Backbone.l2n_attn_layer.", "refine_context.lane_attn."),
    ("Backbone.t2n_attn_layer.", "refine_context.track_attn."),
    ("Backbone.n2n_a_attn_layers.", "refine_attention.agent_layers."),
    ("Backbone.n2n_h_attn_layers.", "refine_attention.history_layers."),
    ("Backbone.n2n_s_attn_layers.", "refine_attention.mode_layers."),
    ("Backbone.traj_refine.", "refine_head."),
    ("Backbone.prob_decoder.", "prob_head."),
)
# inside a module: an official name segment -> ours (None: dropped; TwoLayerMLP's `mlp` is our Sequential itself)
SEGMENTS = {"mlp": None, "mha_prenorm_src": "norm_src", "mha_prenorm_dst": "norm_dst",
            "mha_prenorm_edge": "norm_edge", "ffn_prenorm": "norm_ffn"}


def project_name(name: str) -> str:
    """An official HPNet tensor name → this project's; a ValueError for a name no HPNet module has."""
    for official, ours in MODULES:
        if name.startswith(official):
            rest = [SEGMENTS.get(segment, segment) for segment in name[len(official):].split(".")]
            return ours + ".".join(segment for segment in rest if segment is not None)
    raise ValueError(f"hpnet: {name!r} is not a tensor of the official HPNet (MapEncoder.* / Backbone.*)")


def to_project(weights: StateDict) -> StateDict:
    """Official HPNet weights (a checkpoint's `state_dict`) under this project's names."""
    return {project_name(name): value for name, value in weights.items()}


OFFICIAL_CHECKPOINT = OfficialCheckpoint(
    family="hpnet", preset="hpnet", to_project=to_project,
    description="HPNet (Tang et al., CVPR 2024), github.com/XiaolongTang23/HPNet, HPNet-Argoverse: the Lightning "
                "checkpoints of its Argoverse 1 training (H 20, F 30, K 6; MapEncoder.* / Backbone.*)")
