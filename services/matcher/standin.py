"""Stand-in models for testing the server without weights: labelled as such,
never a segmentation result.

A model object, real (`matcher_model.PacoPartMatcher`) or stand-in, has
- `name`: a label reported by `/health` and with every mask;
- `stand_in`: true for the objects here;
- `settings()`: a JSON-ready dict of its settings, for `/health`;
- `check_params(params)`: the request's `params` made into keyword arguments
  for `segment`, or `ValueError` with a sentence saying what is accepted;
- `segment(reference_image, reference_mask, target_image, **params)`: a PIL
  image of the target's size, luma above 127 inside the part;
  `protocol.CannotMatch` for a request it cannot serve (answered 422), any
  other exception is a failure (answered 500).
It need not be thread-safe: the server calls one `segment` at a time.
"""

from PIL import Image


class ShiftStandIn:
    """The reference mask scaled to the target's size (nearest neighbour) and
    moved by `dx`, `dy` target pixels: a fake that needs no model and whose
    answer a test can predict exactly from the request."""

    name = "stand-in-shift"
    stand_in = True

    def settings(self):
        return {
            "what": "reference mask scaled to the target and shifted by params dx, dy; not a segmenter",
            "params": {"dx": "integer, default 0", "dy": "integer, default 0"},
        }

    def check_params(self, params):
        unknown = sorted(set(params) - {"dx", "dy"})
        if unknown:
            raise ValueError(
                "unknown params {}: the stand-in accepts `dx` and `dy`".format(
                    ", ".join("`{}`".format(k) for k in unknown)
                )
            )
        out = {}
        for key in ("dx", "dy"):
            value = params.get(key, 0)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError("`{}` must be an integer, got {!r}".format(key, value))
            out[key] = value
        return out

    def segment(self, reference_image, reference_mask, target_image, dx=0, dy=0):
        scaled = reference_mask.resize(target_image.size, Image.NEAREST)
        # Pasted onto black rather than rolled, so what leaves the frame is
        # gone, as it would be for a real shift.
        moved = Image.new("L", target_image.size, 0)
        moved.paste(scaled, (dx, dy))
        return moved


STAND_INS = {"shift": ShiftStandIn}
