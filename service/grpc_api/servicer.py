"""The RPCs of `shellpga.v1.ShellPGA`, on the REST app's services (the same registry, sessions,
database and metrics; the logic lives in `service/operations.py` and `fitting_sessions.py`).

Scopes as REST: Project, Reconstruct and FitStream need `fit`; GetModel, ListModels,
GetFitSession and PlayFrames `read`.

FitStream: the first request opens a session (`open`, as POST /v1/fits) or resumes one
(`resume`); the first reply is the session id. Then each request is one frame, fitted and stored
(`FitSessions.fit`, transport "grpc") before its reply is sent, so the session reads the same
over REST (GET /v1/fits/{id}/sequence). Back-pressure: the handler pulls the next request only
after the previous frame's reply was handed to gRPC, and gRPC requests one message at a time
from the transport, so a fast sender is held by HTTP/2 flow control, never by a growing queue.
A frame that cannot be fitted ends the stream with its status (the frames before it stay
stored; resume the session to go on). A client that goes away leaves every frame fitted so far
stored (each is committed as it is computed); frames it sent that were not yet fitted are not
fitted (the handler checks the call is active before each), and the end is logged. HTTP/2
keepalive pings are answered by gRPC's own threads, so a long solve in the handler thread does
not starve them (a handler never runs on an event loop). Each reply carries the frame's
`fallback`, `degenerate`, `flags` and `message` (see FrameFit in the proto).

PlayFrames: REST's playback (GET /v1/fits/{id}/frames, `operations.playback`): the request is
checked as REST's query (range, size, level, tolerance) before the header (with the level's
faces) is sent, then each frame is sent as it is decoded, its vertices as doubles.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

import grpc
from shellpga.api.grpc_stubs import shellpga_pb2 as pb
from shellpga.api.grpc_stubs import shellpga_pb2_grpc as pb_grpc
from shellpga.api.schemas import Scope

from ..catalog import model_info
from ..deps import Services
from ..errors import InvalidInput, ShuttingDown
from ..fitting_sessions import session_info
from ..operations import (
    check_connectivity,
    frame_vertices,
    model_row,
    model_rows,
    open_session,
    playback,
    project_vertices,
    reconstruct_shape,
)
from . import convert
from .status import rpc

log = logging.getLogger("shellpga.service.grpc")

TRANSPORT = "grpc"


class ShellPGAServicer(pb_grpc.ShellPGAServicer):
    """`shellpga.v1.ShellPGA` on one app's `Services`."""

    def __init__(self, services: Services):
        self.services = services

    # --- models ---------------------------------------------------------------------------------

    @rpc(Scope.read)
    def GetModel(self, request: pb.GetModelRequest, context) -> pb.ModelInfo:
        return convert.model_info(model_info(model_row(self.services, request.model_id)))

    @rpc(Scope.read)
    def ListModels(self, request: pb.ListModelsRequest, context) -> pb.ListModelsReply:
        rows = model_rows(self.services)
        return pb.ListModelsReply(models=[convert.model_info(model_info(r)) for r in rows])

    @rpc(Scope.read)
    def GetFitSession(self, request: pb.GetFitSessionRequest, context) -> pb.FitSessionInfo:
        sessions = self.services.fit_sessions
        return convert.fit_session_info(sessions.info(sessions.row(request.session_id)))

    @rpc(Scope.read)
    def PlayFrames(self, request: pb.PlayFramesRequest, context) -> Iterator[pb.PlayFramesReply]:
        query = convert.playback_request(request)
        played = playback(self.services, request.session_id, query)
        yield convert.playback_header(played.header, played.faces)
        for frame in played.frames:
            yield convert.played_frame(frame)

    # --- projection -----------------------------------------------------------------------------

    @rpc(Scope.fit)
    def Project(self, request: pb.ProjectRequest, context) -> pb.ProjectReply:
        entry = self.services.registry.entry(request.model_id)
        x = convert.rows(request.vertices, "vertices")
        check_connectivity(entry, x, None, "the mesh")
        metric = convert.projection_metric(request.metric)
        result = project_vertices(self.services, entry, x, request.return_mesh, metric)
        return convert.project_reply(result)

    @rpc(Scope.fit)
    def Reconstruct(self, request: pb.ReconstructRequest, context) -> pb.Mesh:
        body = convert.reconstruct_request(request)
        entry = self.services.registry.entry(request.model_id)
        shape, faces = reconstruct_shape(self.services, entry, body.alpha, body.rho, body.level)
        return convert.mesh(shape, faces)

    # --- fitting --------------------------------------------------------------------------------

    def _session(self, first: pb.FitRequest):
        """The session row the stream's first request opens or resumes."""
        kind = first.WhichOneof("request")
        sessions = self.services.fit_sessions
        if kind == "open":
            return open_session(self.services, convert.open_request(first.open))
        if kind == "resume":
            return sessions.row(first.resume.session_id)
        raise InvalidInput(
            "the first request of a FitStream must be `open` (model, layout, gamma) or `resume` "
            f"(a session id), got {kind or 'an empty request'}"
        )

    @rpc(Scope.fit)
    def FitStream(
        self, request_iterator: Iterator[pb.FitRequest], context
    ) -> Iterator[pb.FitReply]:
        first = next(request_iterator, None)
        if first is None:
            return
        row = self._session(first)
        session_id = row.id
        L = session_info(row)["markers"]
        sessions = self.services.fit_sessions
        metrics = self.services.metrics
        metrics.fit_sessions_open.inc()
        answered = 0

        def ended():  # gRPC's callback when the call ends, for whatever reason
            if context.code() not in (None, grpc.StatusCode.OK) or not context.is_active():
                log.info(
                    "gRPC FitStream %s ended (%s) after %d frame(s) answered",
                    session_id,
                    context.code() or "the client cancelled or went away",
                    answered,
                )

        context.add_callback(ended)
        try:
            yield pb.FitReply(session_id=session_id)
            for request in request_iterator:  # one at a time: the back-pressure
                if not context.is_active():  # the client went away: no fit for nobody
                    log.info(
                        "gRPC FitStream %s: the client went away; the frames it sent after %d "
                        "answered are not fitted",
                        session_id,
                        answered,
                    )
                    return
                if self.services.streams.draining:
                    raise ShuttingDown(
                        f"the server is shutting down: {answered} frame(s) of this stream were "
                        "answered and stored, this one was not fitted; after the restart, resume "
                        "from the session's frame count"
                    )
                if request.WhichOneof("request") != "frame":
                    raise InvalidInput(
                        "after the first request every FitStream request is one `frame`"
                    )
                frame = request.frame
                x = convert.markers(frame, L)
                result = sessions.fit(
                    session_id, [x], TRANSPORT, allow_missing=frame.allow_missing
                )[0]
                vertices = None
                if frame.return_vertices:
                    entry = self.services.registry.entry(row.model_id)
                    vertices = frame_vertices(entry, result.alpha, result.rho, result.rigid, "full")
                yield convert.frame_reply(result, vertices)
                answered += 1
        finally:
            metrics.fit_sessions_open.dec()
