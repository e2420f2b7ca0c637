"""Networks of the world model: plain ``nn.Module``s (tensors in, tensors out, any leading dims)
and the factories that wrap them as ``TensorDictModule``s (see ``factories.py``)."""

from tclewm_rl.modules.action_embed import ActionEmbedder
from tclewm_rl.modules.action_norm import StackedActionStandardizer
from tclewm_rl.modules.dit_policy import DiTHead, DiTHeadConfig, VisualTokenPooler, visual_tokens
from tclewm_rl.modules.encoder import IMAGENET_MEAN, IMAGENET_STD, MultiViewEncoder, ProjectorMLP
from tclewm_rl.modules.factories import (
    make_encoder,
    make_encoder_module,
    make_predictor,
    make_predictor_module,
    make_vit,
    make_world_model,
    parameter_count,
)
from tclewm_rl.modules.oracle import OracleStateHead, StateFeatures
from tclewm_rl.modules.policy import (
    ActionChunkExecutor,
    ActionNormalizer,
    FlowMatchingPolicy,
    ViewTokensAdapter,
    VisualEncoder,
    euler_sample,
    make_bc_policy,
    make_bc_policy_from_hparams,
)
from tclewm_rl.modules.predictor import ActionConditionedPredictor, AdaLNZeroBlock, ARPredictor
from tclewm_rl.modules.presets import (
    PRESETS,
    EncoderConfig,
    PredictorConfig,
    WorldModelConfig,
    get_preset,
)
from tclewm_rl.modules.vit import Attention, FeedForward, ViT, ViTBlock

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "PRESETS",
    "ARPredictor",
    "ActionChunkExecutor",
    "ActionNormalizer",
    "DiTHead",
    "DiTHeadConfig",
    "FlowMatchingPolicy",
    "VisualEncoder",
    "ViewTokensAdapter",
    "VisualTokenPooler",
    "euler_sample",
    "make_bc_policy",
    "make_bc_policy_from_hparams",
    "visual_tokens",
    "ActionConditionedPredictor",
    "ActionEmbedder",
    "AdaLNZeroBlock",
    "Attention",
    "EncoderConfig",
    "FeedForward",
    "MultiViewEncoder",
    "OracleStateHead",
    "PredictorConfig",
    "ProjectorMLP",
    "StackedActionStandardizer",
    "StateFeatures",
    "ViT",
    "ViTBlock",
    "WorldModelConfig",
    "get_preset",
    "make_encoder",
    "make_encoder_module",
    "make_predictor",
    "make_predictor_module",
    "make_vit",
    "make_world_model",
    "parameter_count",
]
