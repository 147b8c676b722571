"""The real model: Matcher (aim-uofa/Matcher) with SAM ViT-H and DINOv2
ViT-L/14, set up as Matcher's PACO-part one-shot part segmentation.

The settings are those of `scripts/paco_part.sh` on top of `main_oss.py`'s
defaults, and the model is built by Matcher's own `build_matcher_oss`, so
nothing of its construction is re-implemented here. The rendered part mask is
the example mask as it is: Matcher's demo (`gradio_demo/oss_ops_inference.py`)
replaces the example with a SAM mask seeded at one pixel for its whole-object
modes; a rendered mask is already exact, so that step is not taken.

torch and Matcher's code are imported when the model is built, so the server
and its tests run without them. Needs a clone of Matcher (its `matcher`,
`segment_anything` and `dinov2` packages, which differ from the upstream ones)
and `requirements.txt` beside this file.
"""

import argparse
import os
import random
import sys

from protocol import CannotMatch

# `main_oss.py`'s defaults for everything `build_matcher_oss` reads, with the
# part-level settings of `scripts/paco_part.sh` (marked) in place.
PACO_PART = dict(
    dinov2_size="vit_large",
    sam_size="vit_h",
    points_per_side=64,
    pred_iou_thresh=0.88,
    sel_stability_score_thresh=0.0,
    stability_score_thresh=0.95,
    iou_filter=0.0,
    box_nms_thresh=1.0,
    output_layer=3,
    dense_multimask_output=0,
    use_dense_mask=0,
    multimask_output=0,
    num_centers=8,
    use_box=True,  # paco_part.sh
    use_points_or_centers=True,  # paco_part.sh
    sample_range=(3, 6),  # paco_part.sh
    max_sample_iterations=128,  # paco_part.sh
    alpha=0.5,  # paco_part.sh
    beta=0.5,  # paco_part.sh
    exp=0.0,  # paco_part.sh
    emd_filter=0.0,
    purity_filter=0.0,
    coverage_filter=0.3,  # paco_part.sh
    use_score_filter=False,
    deep_score_norm_filter=0.1,
    deep_score_filter=0.33,
    topk_scores_threshold=0.7,
    num_merging_mask=5,  # paco_part.sh
)

# Matcher's input side (`--img-size`): DINOv2 ViT-L/14 at 518 = 37 patches.
INPUT_SIZE = 518


class PacoPartMatcher:
    """The server's model object (interface in `standin.py`) around a built
    `matcher.Matcher.Matcher`."""

    name = "matcher-sam-vit-h-dinov2-vit-l14-paco-part"
    stand_in = False

    def __init__(self, matcher, device):
        self.matcher = matcher
        self.device = device

    def settings(self):
        settings = dict(PACO_PART, input_size=INPUT_SIZE, device=str(self.device))
        settings["sample_range"] = list(settings["sample_range"])
        settings["params"] = {"seed": "integer, default 0 (Matcher's prompt sampling)"}
        return settings

    def check_params(self, params):
        unknown = sorted(set(params) - {"seed"})
        if unknown:
            raise ValueError(
                "unknown params {}: this Matcher server accepts `seed`".format(
                    ", ".join("`{}`".format(k) for k in unknown)
                )
            )
        seed = params.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError("`seed` must be a non-negative integer, got {!r}".format(seed))
        return {"seed": seed}

    def segment(self, reference_image, reference_mask, target_image, seed=0):
        return segment(self.matcher, reference_image, reference_mask, target_image, seed)


def build_matcher(sam_checkpoint, dinov2_checkpoint, device=None, matcher_repo=None):
    """SAM ViT-H and DINOv2 ViT-L/14 loaded once from the checkpoints Matcher's
    GETTING_STARTED.md names (`sam_vit_h_4b8939.pth`,
    `dinov2_vitl14_pretrain.pth`), in a `PacoPartMatcher`."""
    if matcher_repo:
        sys.path.insert(0, os.path.abspath(matcher_repo))
    import torch
    from matcher.Matcher import build_matcher_oss

    if device is None:
        device = "cuda:0" if torch.cuda.is_available() else "cpu"
    args = argparse.Namespace(
        sam_weights=sam_checkpoint,
        dinov2_weights=dinov2_checkpoint,
        device=torch.device(device),
        **PACO_PART
    )
    return PacoPartMatcher(build_matcher_oss(args), args.device)


def segment(matcher, reference_image, reference_mask, target_image, seed=0):
    """The target's mask of the part `reference_mask` shows on `reference_image`
    (PIL "RGB", "L" 0/255, "RGB"), as a PIL "L" image of the target's size.

    Inputs go to 518 x 518 as Matcher's data loaders make them (bilinear
    images, nearest-neighbour mask); the answer comes back to the target's
    size as its demo does (bilinear, anything above 0 inside)."""
    import numpy as np
    import torch
    import torch.nn.functional as F
    from PIL import Image
    from torchvision import transforms
    from matcher.common import utils

    to_input = transforms.Compose(
        [transforms.Resize((INPUT_SIZE, INPUT_SIZE)), transforms.ToTensor()]
    )
    device = matcher.device
    reference = to_input(reference_image)[None, None].to(device)  # 1, 1, 3, S, S
    mask = torch.from_numpy(np.array(reference_mask) > 127).float()[None, None]
    mask = F.interpolate(mask, (INPUT_SIZE, INPUT_SIZE), mode="nearest").to(device)
    if not mask.any():
        # Matcher would put a square in the middle instead: refuse.
        raise CannotMatch(
            "the part mask vanishes when scaled to {0}x{0}; send larger views".format(
                INPUT_SIZE
            )
        )
    target = to_input(target_image)[None].to(device)  # 1, 3, S, S
    # Matcher samples its prompts with `random` and torch: seed both per call,
    # as main_oss.py does once per run, so one request gives one answer.
    random.seed(seed)
    utils.fix_randseed(seed)
    with torch.no_grad():
        matcher.set_reference(reference, mask)
        matcher.set_target(target)
        predicted = matcher.predict()  # 1, S, S
        matcher.clear()
    width, height = target_image.size
    predicted = F.interpolate(
        predicted[None].float(), (height, width), mode="bilinear", align_corners=False
    )
    inside = (predicted[0, 0] > 0).cpu().numpy().astype(np.uint8) * 255
    return Image.fromarray(inside)
