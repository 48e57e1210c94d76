"""The gRPC side (api/shellpga.proto, package shellpga.v1): the bidirectional `FitStream`, the
server-streaming `PlayFrames` and the unary `Project`, `Reconstruct`, `GetModel`, `ListModels`,
`GetFitSession`, with the key in the metadata `authorization: Bearer <key>` and every non-OK
status raised as the typed exception."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import grpc
import numpy as np

from ._proto import shellpga_pb2 as pb
from ._proto import shellpga_pb2_grpc as pb_grpc
from .errors import InvalidInput, ShellPGAError, from_grpc
from .frames import FrameStream
from .meshes import Mesh
from .playback import PlaybackStream, PlayedFrame, PlayedFrames
from .results import FitSession, FrameFit, Model, Projection

#: The server's default gRPC port (service/settings.py, SHELLPGA_GRPC_PORT).
DEFAULT_GRPC_PORT = 50051

_CHANNEL_OPTIONS = [
    ("grpc.max_receive_message_length", -1),
    ("grpc.max_send_message_length", -1),
]


def grpc_error(exc: grpc.RpcError) -> ShellPGAError:
    """The typed exception of a failed call (its status code and details)."""
    code = exc.code() if hasattr(exc, "code") else None
    name = code.name if code is not None else "UNKNOWN"
    details = exc.details() if hasattr(exc, "details") else str(exc)
    # the server's REST error code and Retry-After ride along as trailing metadata
    trailing = exc.trailing_metadata() if hasattr(exc, "trailing_metadata") else None
    meta = {
        key: value if isinstance(value, str) else value.decode("utf-8", "replace")
        for key, value in trailing or ()
    }
    return from_grpc(name, details or "", meta.get("shellpga-code"), meta.get("retry-after"))


def frame_fit(m: pb.FrameFit) -> FrameFit:
    """A `FrameFit` message as the dataclass (vertices (M, 3) only when sent)."""
    vertices = np.asarray(m.vertices, dtype=np.float64).reshape(-1, 3) if len(m.vertices) else None
    return FrameFit(
        frame=int(m.frame),
        alpha=np.asarray(m.alpha, dtype=np.float64),
        rho=float(m.rho),
        marker_rms=float(m.marker_rms),
        fit_residual=float(m.fit_residual),
        rounds=int(m.rounds),
        tracked=bool(m.tracked),
        seconds=float(m.seconds),
        rigid=np.asarray(m.rigid, dtype=np.float64).reshape(4, 4),
        fit_rms=float(m.fit_rms),
        vertices=vertices,
        fallback=bool(m.fallback),
        degenerate=bool(m.degenerate),
        flags=tuple(m.flags),
        message=m.message,
        provisional=bool(m.provisional),
    )


def playback_header(m: pb.PlaybackHeader) -> dict[str, Any]:
    """A `PlaybackHeader` as the keys of REST's playback header that apply (vertices are
    doubles: dtype "<f8")."""
    return {
        "session_id": m.session_id,
        "start": int(m.start),
        "stop": int(m.stop),
        "frames": int(m.frames),
        "vertices": int(m.vertices),
        "level": m.level,
        "dtype": "<f8",
        "tolerance": float(m.tolerance),
    }


def played_frame(m: pb.PlayedFrame) -> PlayedFrame:
    return PlayedFrame(
        frame=int(m.frame),
        vertices=np.asarray(m.vertices, dtype=np.float64).reshape(-1, 3),
        exact=bool(m.exact),
        error=float(m.error),
    )


def _first(call, ended: str):
    """The first reply of a streaming call; the typed exception when the call failed, a
    ShellPGAError saying `ended` when it ended without a reply."""
    try:
        return next(call)
    except grpc.RpcError as exc:
        raise grpc_error(exc) from None
    except StopIteration:
        raise ShellPGAError(ended) from None


def _replies(call) -> Iterator:
    """The further replies of a streaming call, a failed call raised as the typed exception."""
    try:
        yield from call
    except grpc.RpcError as exc:
        raise grpc_error(exc) from None


def model_info(m: pb.ModelInfo) -> Model:
    return Model(
        id=m.id,
        name=m.name,
        n=int(m.n),
        vertices=int(m.vertices),
        coarse_vertices=int(m.coarse_vertices),
        K=int(m.K),
        J=int(m.J),
        source=m.source,
        created=m.created,
        faces=int(m.faces),
        eigenvalues=np.asarray(m.eigenvalues, dtype=np.float64),
    )


def marker_layout(layout: dict[str, Any]) -> pb.MarkerLayout:
    """The REST layout dict (`vertex_ids`, or `face_ids` and `barycentric`; `names`) as proto."""
    bary = layout.get("barycentric")
    return pb.MarkerLayout(
        vertex_ids=[int(i) for i in layout.get("vertex_ids") or []],
        face_ids=[int(i) for i in layout.get("face_ids") or []],
        barycentric=[] if bary is None else np.asarray(bary, dtype=np.float64).ravel().tolist(),
        names=[str(n) for n in layout.get("names") or []],
    )


def _flat(x: Any, what: str) -> list[float]:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[-1] != 3:
        raise InvalidInput(f"{what} must be (N, 3), got shape {a.shape}", code="client_check")
    return a.ravel().tolist()


class GrpcClient:
    """A channel to the gRPC server at `target` ("host:port"); `credentials` for TLS."""

    def __init__(
        self,
        target: str,
        api_key: str | None = None,
        timeout: float | None = 120.0,
        credentials: grpc.ChannelCredentials | None = None,
    ):
        self.target = target
        self.timeout = timeout
        if credentials is None:
            self._channel = grpc.insecure_channel(target, options=_CHANNEL_OPTIONS)
        else:
            self._channel = grpc.secure_channel(target, credentials, options=_CHANNEL_OPTIONS)
        self._stub = pb_grpc.ShellPGAStub(self._channel)
        self._metadata = (("authorization", f"Bearer {api_key}"),) if api_key else ()

    def _unary(self, method, request):
        try:
            return method(request, metadata=self._metadata, timeout=self.timeout)
        except grpc.RpcError as exc:
            raise grpc_error(exc) from None

    def list_models(self) -> list[Model]:
        reply = self._unary(self._stub.ListModels, pb.ListModelsRequest())
        return [model_info(m) for m in reply.models]

    def get_model(self, model) -> Model:
        mid = getattr(model, "id", model)
        return model_info(self._unary(self._stub.GetModel, pb.GetModelRequest(model_id=mid)))

    def get_fit(self, session) -> FitSession:
        """A fit session's state (GetFitSession): its frames, `provisional_frames` and `final`
        (the layout and the other settings are REST's: `Client.get_fit`)."""
        sid = getattr(session, "id", session)
        m = self._unary(self._stub.GetFitSession, pb.GetFitSessionRequest(session_id=sid))
        return FitSession.from_json(
            {
                "id": m.id,
                "model_id": m.model_id,
                "markers": m.markers,
                "gamma": m.gamma,
                "level": m.level,
                "frames": m.frames,
                "tracking_radius": m.tracking_radius if m.has_tracking_radius else None,
                "provisional_frames": m.provisional_frames,
                "refitting": m.refitting,
                "final": m.final,
            }
        )

    def project(
        self, model, vertices, return_mesh: bool = False, metric: str = "energy"
    ) -> Projection:
        """P[s] of vertices (M, 3) in the model's input vertex order; metric 'vertex' minimises
        the vertex distance instead of W."""
        request = pb.ProjectRequest(
            model_id=getattr(model, "id", model),
            vertices=_flat(vertices, "vertices"),
            return_mesh=return_mesh,
            metric=metric,
        )
        r = self._unary(self._stub.Project, request)
        return Projection(
            alpha=np.asarray(r.alpha, dtype=np.float64),
            rho=float(r.rho),
            residual=float(r.residual),
            mean_residual=float(r.mean_residual),
            fell_back_to_mean=bool(r.fell_back_to_mean),
            message=r.message,
            iterations=int(r.iterations),
            seconds=float(r.seconds),
            rigid=np.asarray(r.rigid, dtype=np.float64).reshape(4, 4),
            vertices=np.asarray(r.vertices, dtype=np.float64).reshape(-1, 3)
            if len(r.vertices)
            else None,
            metric=r.metric or "energy",
            vertex_distance=r.vertex_distance if r.HasField("vertex_distance") else None,
            mean_vertex_distance=r.mean_vertex_distance
            if r.HasField("mean_vertex_distance")
            else None,
        )

    def reconstruct(self, model, alpha, rho: float = 1.0, level: str = "full") -> Mesh:
        request = pb.ReconstructRequest(
            model_id=getattr(model, "id", model),
            alpha=np.asarray(alpha, dtype=np.float64).ravel().tolist(),
            rho=float(rho),
            level=level,
        )
        m = self._unary(self._stub.Reconstruct, request)
        return Mesh(
            np.asarray(m.vertices, dtype=np.float64).reshape(-1, 3),
            np.asarray(m.faces, dtype=np.int64).reshape(-1, 3),
        )

    def fit_stream(
        self,
        frames: Iterable[Any],
        session=None,
        model=None,
        layout: dict[str, Any] | None = None,
        gamma: float | None = None,
        level: str = "coarse",
        max_rounds: int | None = None,
        tracking_radius: float | None = None,
        return_vertices: bool = False,
        allow_missing: bool = False,
    ) -> FrameStream:
        """Fit `frames` ((L, 3) each) in an existing `session`, or in a new one on `model` with
        `layout`; returns once the server has named the session (`.session_id`)."""
        if (session is None) == (model is None):
            raise ValueError("give either session (to resume) or model and layout (to open)")
        if session is not None:
            first = pb.FitRequest(resume=pb.ResumeFit(session_id=getattr(session, "id", session)))
        else:
            if layout is None:
                raise ValueError("a new session needs its marker layout")
            spec = pb.OpenFit(
                model_id=getattr(model, "id", model), layout=marker_layout(layout), level=level
            )
            if gamma is not None:
                spec.gamma = float(gamma)
            if max_rounds is not None:
                spec.max_rounds = int(max_rounds)
            if tracking_radius is not None:
                spec.tracking_radius = float(tracking_radius)
            first = pb.FitRequest(open=spec)

        def requests() -> Iterator[pb.FitRequest]:
            yield first
            for x in frames:
                markers = np.asarray(x, dtype=np.float64).ravel().tolist()
                frame = pb.Frame(
                    markers=markers, return_vertices=return_vertices, allow_missing=allow_missing
                )
                yield pb.FitRequest(frame=frame)

        call = self._stub.FitStream(requests(), metadata=self._metadata)
        opened = _first(call, "the server ended the fit stream before naming its session")
        session_id = opened.session_id if opened.WhichOneof("reply") == "session_id" else None

        def results() -> Iterator[FrameFit]:
            if session_id is None and opened.WhichOneof("reply") == "frame":
                yield frame_fit(opened.frame)
            for reply in _replies(call):
                if reply.WhichOneof("reply") == "frame":
                    yield frame_fit(reply.frame)

        return FrameStream(session_id, results(), close=call.cancel)

    def play_stream(
        self,
        session,
        start: int = 0,
        stop: int | None = None,
        level: str = "full",
        tolerance: float | None = None,
    ) -> PlaybackStream:
        """Frames start..stop - 1 played back (PlayFrames) as they are decoded: keyframes solved
        exactly, the frames between interpolated to `tolerance` of the bounding-box diagonal
        (server default 1e-3; 0: every frame exact). Returns once the header is in (`.header`,
        `.faces` of the level); iterate it for `PlayedFrame`s."""
        request = pb.PlayFramesRequest(
            session_id=getattr(session, "id", session), start=int(start), level=level
        )
        if stop is not None:
            request.stop = int(stop)
        if tolerance is not None:
            request.tolerance = float(tolerance)
        call = self._stub.PlayFrames(request, metadata=self._metadata)
        first = _first(call, "the server ended the playback before its header")
        if first.WhichOneof("reply") != "header":
            call.cancel()
            raise ShellPGAError("the playback's first reply is not its header")
        faces = np.asarray(first.header.faces, dtype=np.int64).reshape(-1, 3)
        frames = (played_frame(r.frame) for r in _replies(call) if r.WhichOneof("reply") == "frame")
        return PlaybackStream(playback_header(first.header), faces, frames, close=call.cancel)

    def play_frames(
        self,
        session,
        start: int = 0,
        stop: int | None = None,
        level: str = "full",
        tolerance: float | None = None,
    ) -> PlayedFrames:
        """`play_stream` as arrays (`PlayedFrames`, with the level's `faces`): the same frames,
        flags and errors as REST's `Client.play_frames`, vertices in float64."""
        with self.play_stream(session, start, stop, level, tolerance) as played:
            return played.arrays()

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> GrpcClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
