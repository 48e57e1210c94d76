"""Protobuf messages of api/shellpga.proto to arrays and `api.schemas` objects, and back.

Requests are validated by the same pydantic schemas as REST bodies and queries
(`FitSessionCreate`, `ReconstructRequest`, `PlaybackRange`), so both transports accept and refuse
the same input. Replies are built
from the schemas' JSON form (`ModelInfo`, `ProjectionResult`, the stored frame dicts), so both
transports send the same values. Arrays are packed doubles, row-major (see the proto).
"""

from __future__ import annotations

import numpy as np
from shellpga.api import schemas
from shellpga.api.grpc_stubs import shellpga_pb2 as pb
from shellpga.core import CLOSENESS_METRICS
from shellpga.core.errors import MarkerError

from ..errors import InvalidInput


def rows(values, what: str, *, finite: bool = True) -> np.ndarray:
    """Packed doubles as an (N, 3) float64 array; InvalidInput when the count is no multiple of 3
    or (with `finite`) a value is NaN or inf."""
    a = np.asarray(values, dtype=np.float64)
    if a.size % 3:
        raise InvalidInput(f"{what}: {a.size} values are not (N, 3) rows (a multiple of 3)")
    if finite and not np.all(np.isfinite(a)):
        raise InvalidInput(f"{what}: value {int(np.flatnonzero(~np.isfinite(a))[0])} is not finite")
    return a.reshape(-1, 3)


def markers(frame: pb.Frame, L: int) -> np.ndarray:
    """A frame's markers as (L, 3); NaN and inf are left to `check_markers` (NaN rows are
    missing markers when the frame allows them)."""
    n = len(frame.markers)
    if n != 3 * L:
        raise MarkerError(f"a frame must hold {L} markers ({3 * L} values), got {n} values")
    return np.asarray(frame.markers, dtype=np.float64).reshape(L, 3)


def open_request(msg: pb.OpenFit) -> schemas.FitSessionCreate:
    """`OpenFit` as the REST body of POST /v1/fits (pydantic ValidationError when invalid)."""
    layout = msg.layout
    spec: dict = {}
    if layout.vertex_ids:
        spec["vertex_ids"] = list(layout.vertex_ids)
    if layout.face_ids:
        spec["face_ids"] = list(layout.face_ids)
    if layout.barycentric:
        spec["barycentric"] = rows(layout.barycentric, "layout.barycentric").tolist()
    if layout.names:
        spec["names"] = list(layout.names)
    body: dict = {"model_id": msg.model_id, "layout": spec}
    if msg.HasField("gamma"):
        body["gamma"] = msg.gamma
    if msg.level:
        body["level"] = msg.level
    if msg.HasField("max_rounds"):
        body["max_rounds"] = msg.max_rounds
    if msg.HasField("tracking_radius"):
        body["tracking_radius"] = msg.tracking_radius
    return schemas.FitSessionCreate.model_validate(body)


def reconstruct_request(msg: pb.ReconstructRequest) -> schemas.ReconstructRequest:
    """`ReconstructRequest` as the REST body (level default "full")."""
    body = {"alpha": list(msg.alpha), "rho": msg.rho}
    if msg.level:
        body["level"] = msg.level
    return schemas.ReconstructRequest.model_validate(body)


def playback_request(msg: pb.PlayFramesRequest) -> schemas.PlaybackRange:
    """`PlayFramesRequest` as the query of GET /v1/fits/{id}/frames (level default "full",
    tolerance core's default; pydantic ValidationError when invalid)."""
    query: dict = {"start": msg.start}
    if msg.HasField("stop"):
        query["stop"] = msg.stop
    if msg.level:
        query["level"] = msg.level
    if msg.HasField("tolerance"):
        query["tolerance"] = msg.tolerance
    return schemas.PlaybackRange.model_validate(query)


def _flat(a) -> list[float]:
    return np.asarray(a, dtype=np.float64).ravel().tolist()


def _flat_ids(a) -> list[int]:
    return np.asarray(a, dtype=np.int64).ravel().tolist()


def frame_reply(result: schemas.FrameResult, vertices: np.ndarray | None = None) -> pb.FitReply:
    """A stored frame (`fitting_sessions.frame_result`) as a reply."""
    fit = pb.FrameFit(
        frame=int(result.frame),
        alpha=_flat(result.alpha),
        rho=float(result.rho),
        marker_rms=float(result.marker_rms),
        fit_residual=float(result.fit_residual or 0.0),
        rounds=int(result.rounds),
        tracked=bool(result.tracked),
        seconds=float(result.seconds),
        rigid=_flat(result.rigid),
        fit_rms=float(result.fit_rms or 0.0),
        fallback=bool(result.fallback),
        degenerate=bool(result.degenerate),
        provisional=bool(result.provisional),
        flags=list(result.flags),
        message=str(result.message),
    )
    if vertices is not None:
        fit.vertices.extend(_flat(vertices))
    return pb.FitReply(frame=fit)


def projection_metric(metric: str) -> str:
    """A ProjectRequest's metric ("" is the default, 'energy'); InvalidInput for others."""
    metric = metric or "energy"
    if metric not in CLOSENESS_METRICS:
        raise InvalidInput(f"metric must be one of {CLOSENESS_METRICS}, got {metric!r}")
    return metric


def project_reply(result: schemas.ProjectionResult) -> pb.ProjectReply:
    reply = pb.ProjectReply(
        alpha=result.alpha,
        rho=result.rho,
        residual=result.residual,
        mean_residual=result.mean_residual,
        fell_back_to_mean=result.fell_back_to_mean,
        message=result.message,
        iterations=result.iterations,
        seconds=result.seconds,
        rigid=_flat(result.rigid),
        metric=result.metric,
    )
    if result.vertices is not None:
        reply.vertices.extend(_flat(result.vertices))
    if result.vertex_distance is not None:
        reply.vertex_distance = result.vertex_distance
    if result.mean_vertex_distance is not None:
        reply.mean_vertex_distance = result.mean_vertex_distance
    return reply


def mesh(vertices: np.ndarray, faces: np.ndarray) -> pb.Mesh:
    return pb.Mesh(vertices=_flat(vertices), faces=_flat_ids(faces))


def playback_header(header: dict, faces: np.ndarray) -> pb.PlayFramesReply:
    """The first reply of PlayFrames: `operations.Playback`'s header and faces."""
    return pb.PlayFramesReply(header=pb.PlaybackHeader(**header, faces=_flat_ids(faces)))


def played_frame(frame) -> pb.PlayFramesReply:
    """One frame of PlayFrames: a core `PlayedFrame`."""
    played = pb.PlayedFrame(
        frame=int(frame.frame),
        exact=bool(frame.exact),
        error=float(frame.error),
        vertices=_flat(frame.vertices),
    )
    return pb.PlayFramesReply(frame=played)


def fit_session_info(info: dict) -> pb.FitSessionInfo:
    """`FitSessions.info(row)` as a message, by way of the REST `FitSessionInfo` JSON."""
    j = schemas.FitSessionInfo(**info).model_dump(mode="json")
    radius = j.get("tracking_radius")
    return pb.FitSessionInfo(
        id=j["id"],
        model_id=j["model_id"],
        markers=j["markers"],
        gamma=j["gamma"],
        level=j["level"],
        frames=j["frames"],
        has_tracking_radius=radius is not None,
        tracking_radius=radius or 0.0,
        provisional_frames=j["provisional_frames"],
        refitting=j["refitting"],
        final=j["final"],
    )


def model_info(info: dict) -> pb.ModelInfo:
    """`catalog.model_info(row)` as a message, by way of the REST `ModelInfo` JSON."""
    j = schemas.ModelInfo(**info).model_dump(mode="json")
    return pb.ModelInfo(
        id=j["id"],
        name=j["name"],
        n=j["n"],
        vertices=j["vertices"],
        coarse_vertices=j["coarse_vertices"],
        faces=j["faces"],
        K=j["K"],
        J=j["J"],
        eigenvalues=j["eigenvalues"],
        source=j["source"],
        created=j["created"],
    )
