"""The papers the built-in defenses come from (a defense's ``paper`` names one; a plugin gives its own)."""

LANEGCN = {"title": "Learning Lane Graph Representations for Motion Forecasting (LaneGCN; Liang et al., ECCV 2020)",
           "url": "https://arxiv.org/abs/2007.13732"}
ZHANG = {"title": "On Adversarial Robustness of Trajectory Prediction for Autonomous Vehicles (Zhang et al., CVPR 2022)",
         "url": "https://arxiv.org/abs/2201.05057"}
MADRY = {"title": "Towards Deep Learning Models Resistant to Adversarial Attacks (Madry et al., ICLR 2018)",
         "url": "https://arxiv.org/abs/1706.06083"}
SSAT = {"title": "Semi-supervised Semantics-guided Adversarial Training for Robust Trajectory Prediction "
                 "(Jiao et al., ICCV 2023)", "url": "https://arxiv.org/abs/2205.14230"}
