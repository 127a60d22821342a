"""Argoverse 1 motion forecasting: per-sequence CSVs + the two argoverse-api city vector maps (XML).

`discover` finds the CSVs, `city_map` parses and indexes the city maps, `read` converts one CSV into a schema v1
Scenario (map cropped around its agents), `write` writes simulated scenes in the same native layout.
"""
