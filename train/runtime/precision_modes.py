"""The precisions a run can ask for (`--precision`), torch-free so that the CLI and the run configs can name them;
precision.py implements them."""

PRECISIONS = ("auto", "fp32", "bf16", "fp16")
