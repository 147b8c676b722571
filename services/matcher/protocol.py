"""The texpro-flow matcher protocol, model-agnostic: decoding and checking a
`POST /match` body, and encoding the answer.

The client is `src/services/matcher_http.rs`; the protocol is documented in
`docs/services.md` ("`http` matcher"). A request is a JSON object with three
base64 PNG images (`reference_image`, `reference_mask`, `target_image`) and
an optional `params` object; the answer is `{"mask": PNG}` of the target's
size, luma above 127 inside. Everything here raises `RequestError` with the
HTTP status and a sentence naming the field, so a bad request is answered
with a clear 4xx instead of a guess. Written for Python 3.8 (Matcher's
environment) and Pillow only; `server.py` is the HTTP side.
"""

import base64
import binascii
import io
import json

from PIL import Image

IMAGE_FIELDS = ("reference_image", "reference_mask", "target_image")

# The longest image side accepted by default: large enough for any view
# texpro-flow renders (512 by default), small enough that a bad request cannot
# make the server decode a giant image.
DEFAULT_MAX_SIDE = 4096


class RequestError(Exception):
    """A request the server refuses: `status` is the reply's HTTP status."""

    def __init__(self, message, status=400):
        super().__init__(message)
        self.message = message
        self.status = status


class CannotMatch(Exception):
    """A model's refusal of one request it cannot serve (answered 422, which
    the client does not retry)."""


class ModelError(Exception):
    """The model answered something the protocol cannot send (a server bug)."""


class MatchRequest:
    """One decoded, checked `/match` request."""

    def __init__(self, reference_image, reference_mask, target_image, params):
        # The in-context example: the white render of the view (PIL "RGB").
        self.reference_image = reference_image
        # The part's rendered mask on it (PIL "L", 0 or 255), used as it is.
        self.reference_mask = reference_mask
        # The image to segment: the generated reference of the view (PIL "RGB").
        self.target_image = target_image
        # The request's `params` object (a dict), not yet checked by the model.
        self.params = params


def parse_match(raw, max_side=DEFAULT_MAX_SIDE):
    """The `MatchRequest` in the body bytes `raw`, or a `RequestError`."""
    try:
        body = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as err:
        raise RequestError("the body is not UTF-8 text: {}".format(err))
    except ValueError as err:
        raise RequestError("the body is not JSON: {}".format(err))
    if not isinstance(body, dict):
        raise RequestError(
            "the body must be a JSON object with {}, got {}".format(
                ", ".join("`{}`".format(f) for f in IMAGE_FIELDS), type_name(body)
            )
        )
    images = {}
    for field in IMAGE_FIELDS:
        images[field] = decode_image_field(body, field, max_side)
    reference_image = images["reference_image"].convert("RGB")
    reference_mask = binary_mask(images["reference_mask"])
    target_image = images["target_image"].convert("RGB")
    if reference_image.size != reference_mask.size:
        raise RequestError(
            "`reference_image` is {} but `reference_mask` is {}: the mask must "
            "cover the example image pixel for pixel".format(
                size_text(reference_image.size), size_text(reference_mask.size)
            )
        )
    if reference_mask.getbbox() is None:
        # Matcher would quietly replace an empty example with a square in the
        # middle of the image; refuse instead, since that mask is not the part.
        raise RequestError(
            "`reference_mask` has no pixel above 127: there is no part to match"
        )
    params = body.get("params", {})
    if params is None:
        params = {}
    if not isinstance(params, dict):
        raise RequestError(
            "`params` must be a JSON object, got {}".format(type_name(params))
        )
    return MatchRequest(reference_image, reference_mask, target_image, params)


def decode_image_field(body, field, max_side):
    """The image in string field `field` of `body`: base64 (or a base64 data
    URL), size checked from the header before the pixels are decoded."""
    if field not in body:
        raise RequestError("missing field `{}` (a base64 PNG)".format(field))
    text = body[field]
    if not isinstance(text, str):
        raise RequestError(
            "`{}` must be a base64 PNG string, got {}".format(field, type_name(text))
        )
    if text.startswith("data:") and ";base64," in text:
        text = text.split(";base64,", 1)[1]
    try:
        data = base64.b64decode("".join(text.split()), validate=True)
    except (binascii.Error, ValueError) as err:
        raise RequestError("`{}` is not valid base64: {}".format(field, err))
    if not data:
        raise RequestError("`{}` is empty".format(field))
    try:
        image = Image.open(io.BytesIO(data))
    except Exception as err:  # Pillow raises several types for bad bytes.
        raise RequestError(
            "`{}` does not decode as an image: {}".format(field, err)
        )
    width, height = image.size
    if width < 1 or height < 1 or max(width, height) > max_side:
        raise RequestError(
            "`{}` is {}; each side must be between 1 and {} pixels".format(
                field, size_text(image.size), max_side
            ),
            status=413,
        )
    try:
        image.load()
    except Exception as err:
        raise RequestError(
            "`{}` does not decode as an image: {}".format(field, err)
        )
    return image


def binary_mask(image):
    """A PIL "L" image with 255 where the luma of `image` is above 127, else 0
    (the threshold the client applies to the answer)."""
    return image.convert("L").point(lambda v: 255 if v > 127 else 0)


def encode_mask(mask, target_size):
    """The base64 PNG of a model's answer, checked: it must be an image of
    `target_size`; any mode is thresholded at 127 into a 0/255 grey PNG."""
    if not isinstance(mask, Image.Image):
        raise ModelError(
            "the model answered {} instead of a PIL image".format(type_name(mask))
        )
    if mask.size != target_size:
        raise ModelError(
            "the model answered a {} mask for a {} target".format(
                size_text(mask.size), size_text(target_size)
            )
        )
    binary = binary_mask(mask)
    out = io.BytesIO()
    binary.save(out, format="PNG")
    return base64.b64encode(out.getvalue()).decode("ascii"), count_inside(binary)


def count_inside(mask):
    """How many pixels of a 0/255 "L" mask are inside."""
    return mask.histogram()[255]


def size_text(size):
    return "{}x{}".format(size[0], size[1])


def type_name(value):
    """The JSON name of a decoded value's type, for messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__
