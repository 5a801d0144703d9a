"""Model families beside WB-VIMA: the image baselines of the paper's main comparison.

``resnet`` is the ResNet-18 image encoder (GroupNorm, torchvision weight import), ``rgb_dp`` the image
diffusion policy (Chi et al. 2023, as the paper's appendix builds it), ``act`` the action chunking
transformer (Zhao et al. 2023), and ``heads`` the small policy-head interface that picks a family's
init / loss / act functions from its config. WB-VIMA itself stays in ``networks.py`` / ``diffusion.py``.
"""
