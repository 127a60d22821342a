"""SmartPretrain's default hyper-parameters, defined once (torch-free, so the CLI can show them as its defaults).

τ = 0.07 is the official code's `--contra_t` (the paper gives no value); m0 = 0.996 raised to 1 on a cosine
schedule is the paper's §4; λ = 1 weighs TRL against TCL (L = L_TCL + λ·L_TRL).
"""

DEFAULT_TAU = 0.07
DEFAULT_BASE_MOMENTUM = 0.996
DEFAULT_LAMBDA = 1.0

# Names the objective's options accept, for `sp-train --help` without torch: the reconstruction losses of
# ssl/trl.py (RECON_LOSSES) and the pair samplings of train/data/views.py (PAIR_SAMPLINGS); a test keeps them equal.
RECON_LOSS_NAMES = ("l1", "smooth_l1", "smooth_l1_sum")
PAIR_SAMPLING_NAMES = ("uniform", "anchor-first")
DEFAULT_PAIR_SAMPLING = "uniform"
