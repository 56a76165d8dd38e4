# SPDX-License-Identifier: Apache-2.0
"""The priormotion ops. Each is `torch.ops.priormotion.<name>` (native, dispatcher-registered) with a
Python wrapper choosing native vs the plain PyTorch reference (`backend="auto"|"native"|"reference"`)
and a `<name>_reference` function that is the test oracle and the definition of its semantics."""
from .attention_mlp import attention_mlp, attention_mlp_reference
from .conv3x3_fused import conv3x3_fused, conv3x3_fused_reference
from .conv3x3_winograd import conv3x3_winograd, conv3x3_winograd_reference, conv3x3_winograd_weight
from .fsd_corner_decode import fsd_corner_decode, fsd_corner_decode_reference
from .fsd_decode import fsd_corner_weight, fsd_decode, fsd_decode_reference
from .fsd_tapsum_decode import fsd_tapsum_decode, fsd_tapsum_decode_reference, fsd_tapsum_weight
from .layer_norm_rows import layer_norm_rows, layer_norm_rows_reference
from .lstm_final_state import lstm_final_state, lstm_final_state_reference
from .motion_heads import motion_heads, motion_heads_reference
from .motion_outputs import motion_outputs, motion_outputs_reference
from .motion_postprocess import motion_postprocess, motion_postprocess_reference
from .occupancy_conv import occupancy_conv, occupancy_conv_reference
from .occupancy_stem import occupancy_stem, occupancy_stem_reference
from .phase_shuffle import phase_shuffle, phase_shuffle_reference
from .sgru_step import (sgru_forward, sgru_rollout, sgru_rollout_reference, sgru_step,
                        sgru_step_reference, sgru_z_terms)
from .stable_topk import stable_topk, stable_topk_reference
from .upsample_concat import upsample_concat, upsample_concat_reference
from .window_attention import window_attention_pca, window_attention_ssa, window_attention_tsa
from .voxel_cells import voxel_cells, voxel_cells_reference
from .voxel_scatter import (DEFAULT_EXTENTS, DEFAULT_VOXEL_SIZE, voxel_indices, voxel_scatter,
                            voxel_scatter_reference, voxelize)

__all__ = ["motion_heads", "motion_heads_reference", "motion_outputs", "motion_outputs_reference", "motion_postprocess",
           "motion_postprocess_reference", "voxel_scatter",
           "voxel_scatter_reference", "voxelize", "voxel_indices", "DEFAULT_VOXEL_SIZE",
           "DEFAULT_EXTENTS", "sgru_step", "sgru_step_reference", "sgru_rollout",
           "sgru_rollout_reference", "sgru_z_terms", "sgru_forward", "window_attention_tsa",
           "window_attention_ssa", "window_attention_pca", "upsample_concat", "fsd_decode",
           "fsd_decode_reference", "fsd_corner_weight", "fsd_tapsum_decode", "fsd_tapsum_decode_reference",
           "fsd_tapsum_weight", "fsd_corner_decode", "fsd_corner_decode_reference", "occupancy_conv",
           "occupancy_conv_reference", "occupancy_stem", "occupancy_stem_reference", "phase_shuffle",
           "phase_shuffle_reference",
           "upsample_concat_reference", "layer_norm_rows", "layer_norm_rows_reference",
           "lstm_final_state", "lstm_final_state_reference", "voxel_cells",
           "voxel_cells_reference", "attention_mlp", "attention_mlp_reference", "stable_topk",
           "stable_topk_reference", "conv3x3_fused", "conv3x3_fused_reference",
           "conv3x3_winograd", "conv3x3_winograd_reference", "conv3x3_winograd_weight"]
