"""The probes as text: what `sp-train probe` prints."""

from __future__ import annotations

from smartpretrain.train.probe.heldout import HeldOutSet


def format_probes(values: dict[str, float], what: str, heldout: HeldOutSet, batch_size: int) -> str:
    lines = [what,
             f"held out: {len(heldout.scenarios)} scenarios with a {max(heldout.horizons_s):g} s future, "
             f"{len(heldout.pairs)} window pairs (H = {heldout.history} steps)"
             + (f"; not usable: {dict(heldout.skipped)}" if heldout.skipped else "")]
    if "retrieval_top1" in values:
        lines.append(f"cross-window retrieval ({values['retrieval_queries']:.0f} agents of windows t; candidates: "
                     f"every agent of the {batch_size} windows t' of their batch; cosine)")
        for k in (1, 5):
            hit, chance = values[f"retrieval_top{k}"], values[f"retrieval_chance_top{k}"]
            lines.append(f"  top-{k}  {hit:7.1%}   chance {chance:.1%}")
    if "probe_ade" in values:
        lines.append(f"linear probe (ridge {values['probe_ridge']:g}, cross-validated by scene) of the displacement "
                     f"at {', '.join(f'+{h:g}' for h in heldout.horizons_s)} s in the agent's frame, "
                     f"{values['probe_agents']:.0f} agents")
        lines.append(f"  ADE {values['probe_ade']:.3f} m   constant velocity {values['cv_ade']:.3f} m   "
                     f"error removed {values['probe_cv_error_removed']:+.1%}")
        lines.append("  " + "   ".join(f"+{h:g} s: {values[f'probe_de_{h:g}s']:.3f} (cv {values[f'cv_de_{h:g}s']:.3f})"
                                       for h in heldout.horizons_s))
    if "effective_rank" in values:
        lines.append(f"embedding health ({values['health_agents']:.0f} agents): effective rank "
                     f"{values['effective_rank']:.1f} of {values['embed_dim']:.0f}, mean pairwise cosine "
                     f"{values['mean_pairwise_cos']:.3f}")
    return "\n".join(lines)
