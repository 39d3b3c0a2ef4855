"""The values of t2s-train / t2s-eval / t2s-reconstruct's enumerated options, in one module without torch
so that the command lines offer them as choices (``--touch-points <charts|oracle>``) at no start-up cost;
the modules that use them import them from here (t2s_data.choices holds the data floor's)."""

from __future__ import annotations

from t2s_data.choices import FRAMES as PRED_FRAMES  # the frame of mesh / point-cloud files given as --pred
from t2s_data.choices import choice  # noqa: F401  (re-exported: the annotation of an enumerated option)

TOUCH_POINTS = ("charts", "oracle")  # fusion / refinement input: predicted charts, or GT patches (an oracle)
TOUCH_POINTS_HELP = ("touch points voxelised by the fusion decoder (and fitted by refinement): charts = sampled on "
                     "the TouchCNN's predicted charts, what a robot has at test time; oracle = the ground-truth "
                     "contact patches, an upper bound (t2s_train.data.TOUCH_POINTS)")
INFERENCE_PRECISIONS = ("fp32", "bf16")  # sampling / decoding: fp32, or bf16 autocast (t2s_train.inference)
STARTS = ("noise", "target")  # where a policy reconstruction's denoising starts (t2s_train.policy.env)
REWARDS = ("ldiff", "cd")  # the policy's reward: Eq. 5 on L_diff, or the relative Chamfer drop
ACTION_CHOICES = ("first", "spread", "random")  # t2s-reconstruct --actions (random: seeded per object)
METRICS = ("cd", "emd")  # t2s-eval --metric
METRIC_FRAMES = ("canonical", "sim", "none")  # t2s-eval --frame
CD_UNITS = ("activevt", "l2")  # t2s-eval --units
GT_POINTS = ("auto", "stored", "mesh")  # t2s-eval --gt-points: a store's own GT points (import-activevt) or mesh samples
