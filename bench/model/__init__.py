"""The LaneGCN-style predictor and the SSAT head."""
