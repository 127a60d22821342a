"""Representation probes of a frozen encoder: cross-window retrieval, a linear probe of the future, embedding health.

Why: a fine-tune tells whether pre-training helped only after hours, and at small budgets it mostly measures a
faster start. These probes read the encoder alone, in seconds, on a fixed held-out set, so they can run during
pre-training (`sp-train pretrain --probe-every N --probe-shards VAL`) and on any checkpoint or exported encoder
(`sp-train probe RUN --shards VAL`). Every probe reads `encode` (what fine-tuning transfers), never the SSL heads.
"""
