"""PEBBLE reward learning as pure JAX kernels: the state-entropy intrinsic reward for
unsupervised pretraining (`knn`), the Bradley-Terry reward ensemble and its preference
buffer (`reward_model`), and query sampling from the replay buffer (`queries`)."""

from jax_kernels.preference.knn import (
    KnnRewardParams,
    RunningStats,
    init_knn_params,
    init_stats,
    intrinsic_reward,
    knn_distance,
    knn_log_distance,
    make_knn_reward_fn,
    normalize,
    refresh_knn_params,
    update,
)
from jax_kernels.preference.queries import (
    Queries,
    disagreement_queries,
    disagreement_scores,
    gather_segments,
    uniform_queries,
)
from jax_kernels.preference.reward_model import (
    PreferenceBuffer,
    RewardModel,
    RewardModelConfig,
    RewardModelState,
    RewardParams,
    add_preferences,
    bradley_terry_loss,
    init_preferences,
    make_reward_model,
    preference_probability,
    preference_targets,
)

__all__ = [
    "KnnRewardParams",
    "PreferenceBuffer",
    "Queries",
    "RewardModel",
    "RewardModelConfig",
    "RewardModelState",
    "RewardParams",
    "RunningStats",
    "add_preferences",
    "bradley_terry_loss",
    "disagreement_queries",
    "disagreement_scores",
    "gather_segments",
    "init_knn_params",
    "init_preferences",
    "init_stats",
    "intrinsic_reward",
    "knn_distance",
    "knn_log_distance",
    "make_knn_reward_fn",
    "make_reward_model",
    "normalize",
    "preference_probability",
    "preference_targets",
    "refresh_knn_params",
    "uniform_queries",
    "update",
]
