from .base import QoQPolicy
from .flow import FlowMatchingPolicy
from .mlp import GaussianMLP
from .registry import BUILTINS, build, checkpoint_extra, history_of, is_checkpoint, load_checkpoint, load_policy, loss_kind_of, save_checkpoint
from .transformer import GaussianTransformer

__all__ = ["QoQPolicy", "GaussianMLP", "GaussianTransformer", "FlowMatchingPolicy", "BUILTINS", "build",
           "checkpoint_extra", "is_checkpoint", "load_checkpoint", "load_policy", "save_checkpoint", "history_of", "loss_kind_of"]
