"""Image encoders used by feature lifting and goal localization.

One interface (:class:`ImageEncoder`: dense features with cell pixel coordinates, category queries
with relevancy read-outs, whole-image categories, patch tokens), chosen by configuration
(:class:`EncoderSettings`, environment prefix ``GSM_ENCODER_``) and built by :func:`load_encoder`:

* ``efficientnet-lite0`` (default, real ImageNet weights shipped as a package; closed vocabulary),
* ``clip`` / ``siglip`` / ``dinov2`` from local ``transformers`` directories,
* ``oracle``: the simulator's semantic channel, for the ground-truth ablation rows only.

Heavy modules (torch models) are imported only when an encoder is built.
"""

from shared.encoders.base import (
    Classification,
    DenseFeatures,
    EncoderIdentity,
    ImageEncoder,
    PatchFeatures,
    Query,
    Readout,
    cell_bilinear,
    relevancy_from_logits,
)
from shared.encoders.config import CANONICAL_NEGATIVES, EncoderSettings
from shared.encoders.errors import (
    EncoderCapabilityError,
    EncoderError,
    EncoderInputError,
    EncoderMismatchError,
    EncoderUnavailableError,
    UnknownCategoryError,
)
from shared.encoders.factory import clear_encoder_cache, encoder_name_for, load_encoder
from shared.encoders.imagenet_vocab import IIN_CATEGORIES, canonical_category

__all__ = [
    "CANONICAL_NEGATIVES",
    "IIN_CATEGORIES",
    "Classification",
    "DenseFeatures",
    "EncoderCapabilityError",
    "EncoderError",
    "EncoderIdentity",
    "EncoderInputError",
    "EncoderMismatchError",
    "EncoderSettings",
    "EncoderUnavailableError",
    "ImageEncoder",
    "PatchFeatures",
    "Query",
    "Readout",
    "UnknownCategoryError",
    "canonical_category",
    "cell_bilinear",
    "clear_encoder_cache",
    "encoder_name_for",
    "load_encoder",
    "relevancy_from_logits",
]
