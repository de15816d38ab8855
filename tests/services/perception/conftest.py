"""Perception tests share two CPU cores with other work: keep torch to them."""

import torch

torch.set_num_threads(2)
