"""The Matcher server for texpro-flow's `http` matcher protocol.

Matcher (aim-uofa/Matcher) ships no server; this one loads SAM ViT-H and
DINOv2 ViT-L/14 once and answers `POST /match` (one part, one view) and
`GET /health`, as `docs/services.md` describes and `src/services/matcher_http.rs`
sends. Start it with the weights Matcher's GETTING_STARTED.md names:

    python services/matcher/server.py --matcher-repo ~/Matcher \\
        --sam models/sam_vit_h_4b8939.pth --dinov2 models/dinov2_vitl14_pretrain.pth

`--stand-in shift` serves a labelled fake instead (no torch, no weights), for
tests. The HTTP layer is the standard library's; the model is called under a
lock, since Matcher keeps per-call state on its object. Python 3.8+ (Matcher's
environment), Pillow.
"""

import argparse
import hmac
import json
import os
import socket
import sys
import threading
import time
import traceback
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import protocol  # noqa: E402
from standin import STAND_INS  # noqa: E402

# The client's default URL is http://127.0.0.1:8090 (`src/services/config.rs`).
DEFAULT_PORT = 8090
# Three base64 PNGs of 4096 x 4096 RGB stay well under this.
DEFAULT_MAX_BODY_MB = 256
PROTOCOL = "texpro-flow matcher 1"


class MatcherServer(ThreadingHTTPServer):
    """A threading HTTP server holding one model, called one request at a time."""

    daemon_threads = True

    def __init__(
        self,
        address,
        model,
        max_body=DEFAULT_MAX_BODY_MB << 20,
        max_side=protocol.DEFAULT_MAX_SIDE,
        api_key=None,
        quiet=False,
    ):
        self.address_family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
        self.model = model
        self.lock = threading.Lock()
        self.max_body = max_body
        self.max_side = max_side
        self.api_key = api_key
        self.quiet = quiet
        self.served = 0
        super().__init__(address, Handler)

    @property
    def url(self):
        host, port = self.server_address[:2]
        if ":" in host:
            host = "[{}]".format(host)
        return "http://{}:{}".format(host, port)

    def health(self):
        return {
            "status": "ok",
            "protocol": PROTOCOL,
            "model": self.model.name,
            "stand_in": bool(self.model.stand_in),
            "settings": self.model.settings(),
            "busy": self.lock.locked(),
            "served": self.served,
        }


class Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "texpro-matcher/1"

    def do_GET(self):
        path = self.path.split("?", 1)[0]
        if path == "/health":
            self.reply(200, self.server.health())
        elif path == "/match":
            self.reply(405, {"error": "use POST for /match"}, [("Allow", "POST")])
        else:
            self.not_found(path)

    def do_POST(self):
        path = self.path.split("?", 1)[0]
        if path == "/match":
            self.match()
            return
        self.discard_body()
        if path == "/health":
            self.reply(405, {"error": "use GET for /health"}, [("Allow", "GET")])
        else:
            self.not_found(path)

    def do_PUT(self):
        self.discard_body()
        self.reply(405, {"error": "this server answers POST /match and GET /health"})

    do_DELETE = do_PATCH = do_PUT

    def match(self):
        server = self.server
        if not self.authorised():
            self.discard_body()
            self.reply(401, {"error": "missing or wrong bearer token"})
            return
        try:
            raw = self.read_body()
            request = protocol.parse_match(raw, server.max_side)
            try:
                params = server.model.check_params(request.params)
            except ValueError as err:
                raise protocol.RequestError("bad `params`: {}".format(err))
        except protocol.RequestError as err:
            self.reply(err.status, {"error": err.message})
            return
        started = time.monotonic()
        with server.lock:
            try:
                mask = server.model.segment(
                    request.reference_image,
                    request.reference_mask,
                    request.target_image,
                    **params
                )
                encoded, inside = protocol.encode_mask(mask, request.target_image.size)
            except protocol.CannotMatch as err:
                self.reply(422, {"error": "cannot match this request: {}".format(err)})
                return
            except Exception as err:
                traceback.print_exc(file=sys.stderr)
                self.reply(
                    500,
                    {"error": "the model failed: {}: {}".format(type(err).__name__, err)},
                )
                return
            server.served += 1
        seconds = time.monotonic() - started
        self.log_message(
            "matched %s example onto %s target: %d pixels inside, %.2f s",
            protocol.size_text(request.reference_image.size),
            protocol.size_text(request.target_image.size),
            inside,
            seconds,
        )
        self.reply(
            200,
            {
                "mask": encoded,
                "model": server.model.name,
                "stand_in": bool(server.model.stand_in),
                "matched_pixels": inside,
                "seconds": round(seconds, 3),
            },
        )

    def authorised(self):
        if self.server.api_key is None:
            return True
        sent = self.headers.get("Authorization", "")
        expected = "Bearer " + self.server.api_key
        return hmac.compare_digest(sent.encode("utf-8"), expected.encode("utf-8"))

    def content_length(self):
        """The request's body length; `RequestError` when it is missing or too
        long (the connection is then closed, since the body stays unread)."""
        if "chunked" in self.headers.get("Transfer-Encoding", "").lower():
            self.close_connection = True
            raise protocol.RequestError(
                "chunked bodies are not supported: send a Content-Length", 411
            )
        text = self.headers.get("Content-Length")
        if text is None:
            self.close_connection = True
            raise protocol.RequestError("the request has no Content-Length", 411)
        try:
            length = int(text)
            if length < 0:
                raise ValueError
        except ValueError:
            self.close_connection = True
            raise protocol.RequestError("bad Content-Length `{}`".format(text))
        if length > self.server.max_body:
            self.close_connection = True
            raise protocol.RequestError(
                "the body is {} bytes, more than this server's limit of {} bytes".format(
                    length, self.server.max_body
                ),
                413,
            )
        return length

    def read_body(self):
        length = self.content_length()
        data = self.rfile.read(length)
        if len(data) != length:
            self.close_connection = True
            raise protocol.RequestError(
                "the body ended after {} of {} bytes".format(len(data), length)
            )
        return data

    def discard_body(self):
        """Reads and drops the body of a request refused before reading it, so
        the next request on the connection starts where it should."""
        try:
            self.read_body()
        except protocol.RequestError:
            self.close_connection = True

    def not_found(self, path):
        self.reply(
            404,
            {"error": "no `{}` here: this server answers POST /match and GET /health".format(path)},
        )

    def reply(self, status, payload, headers=()):
        body = json.dumps(payload).encode("utf-8")
        try:
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            for key, value in headers:
                self.send_header(key, value)
            if self.close_connection:
                self.send_header("Connection", "close")
            self.end_headers()
            self.wfile.write(body)
        except (BrokenPipeError, ConnectionResetError):
            # The client gave up (a timeout); it will retry or report it.
            self.close_connection = True

    def send_error(self, code, message=None, explain=None):
        """Errors the standard library raises itself (a malformed request line,
        headers too long, an unknown method) as JSON like every other error."""
        self.close_connection = True
        self.reply(code, {"error": message or explain or "HTTP {}".format(code)})

    def log_message(self, format, *args):
        if not self.server.quiet:
            sys.stderr.write(
                "matcher-server: {} {}\n".format(self.address_string(), format % args)
            )


def load_model(args):
    """The model the arguments ask for; exits with a clear message when the
    weights or Matcher's code are missing."""
    if args.stand_in:
        return STAND_INS[args.stand_in]()
    for flag, path in (("--sam", args.sam), ("--dinov2", args.dinov2)):
        if not os.path.isfile(path):
            sys.exit(
                "matcher-server: {} `{}` is not a file; download the weights as "
                "Matcher's GETTING_STARTED.md says".format(flag, path)
            )
    try:
        import matcher_model

        return matcher_model.build_matcher(
            args.sam, args.dinov2, device=args.device, matcher_repo=args.matcher_repo
        )
    except ImportError as err:
        sys.exit(
            "matcher-server: cannot import Matcher's code or its dependencies ({}); "
            "install services/matcher/requirements.txt and pass --matcher-repo with a "
            "clone of https://github.com/aim-uofa/Matcher".format(err)
        )


def parse_args(argv):
    parser = argparse.ArgumentParser(
        description="Matcher (SAM ViT-H + DINOv2 ViT-L/14, PACO-part settings) behind "
        "texpro-flow's `http` matcher protocol: POST /match, GET /health."
    )
    parser.add_argument("--sam", help="SAM ViT-H checkpoint, e.g. models/sam_vit_h_4b8939.pth")
    parser.add_argument(
        "--dinov2", help="DINOv2 ViT-L/14 checkpoint, e.g. models/dinov2_vitl14_pretrain.pth"
    )
    parser.add_argument(
        "--matcher-repo",
        default=os.environ.get("MATCHER_REPO"),
        help="a clone of aim-uofa/Matcher (default $MATCHER_REPO; else it must be importable)",
    )
    parser.add_argument("--device", help="torch device (default cuda:0 when available, else cpu)")
    parser.add_argument(
        "--stand-in",
        choices=sorted(STAND_INS),
        help="serve a labelled stand-in instead of Matcher (tests; no torch, no weights)",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help="port (default {}; 0 picks a free one, printed on stdout)".format(DEFAULT_PORT),
    )
    parser.add_argument(
        "--max-side",
        type=int,
        default=protocol.DEFAULT_MAX_SIDE,
        help="longest image side accepted (default %(default)s)",
    )
    parser.add_argument(
        "--max-body-mb",
        type=int,
        default=DEFAULT_MAX_BODY_MB,
        help="largest request body in MiB (default %(default)s)",
    )
    parser.add_argument(
        "--api-key-env",
        help="environment variable holding a bearer token that /match requests must send",
    )
    parser.add_argument(
        "--exit-on-stdin-eof",
        action="store_true",
        help="stop when standard input closes (a parent process that dies takes the server with it)",
    )
    parser.add_argument("--quiet", action="store_true", help="no log line per request")
    args = parser.parse_args(argv)
    if args.stand_in:
        if args.sam or args.dinov2:
            parser.error("--stand-in serves no weights: drop --sam and --dinov2")
    elif not (args.sam and args.dinov2):
        parser.error("--sam and --dinov2 are required (or --stand-in for tests)")
    if args.api_key_env is not None and not os.environ.get(args.api_key_env):
        parser.error("--api-key-env {}: that variable is not set".format(args.api_key_env))
    return args


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    model = load_model(args)
    api_key = os.environ[args.api_key_env] if args.api_key_env else None
    server = MatcherServer(
        (args.host, args.port),
        model,
        max_body=args.max_body_mb << 20,
        max_side=args.max_side,
        api_key=api_key,
        quiet=args.quiet,
    )
    label = " (a stand-in, not a segmenter)" if model.stand_in else ""
    print("listening on {} model {}{}".format(server.url, model.name, label), flush=True)
    if args.exit_on_stdin_eof:

        def lifeline():
            while sys.stdin.buffer.read(4096):
                pass
            server.shutdown()

        threading.Thread(target=lifeline, daemon=True).start()
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


if __name__ == "__main__":
    main()
