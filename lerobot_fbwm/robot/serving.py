"""Serving ``fbwm`` through LeRobot's async inference (``policy_server`` + ``robot_client``, gRPC).

LeRobot 0.6.1's ``python -m lerobot.async_inference.policy_server`` imports no plugins and refuses every
policy type outside ``lerobot.async_inference.constants.SUPPORTED_POLICIES``. ``lerobot-fbwm-policy-server``
takes the same flags: it imports the plugins, adds ``fbwm`` to that list and runs LeRobot's ``PolicyServer``
subclassed for the feedback observer (``FeedbackPolicyServer``). The robot side is LeRobot's own
``python -m lerobot.async_inference.robot_client``, which imports plugins itself.

The observer's belief update assumes the robot ran the chunk it was given. Through the server it runs a
merge instead: the client keeps a queue, merges each new chunk into it with ``--aggregate_fn_name`` and
asks for the next chunk when the queue is ``--chunk_size_threshold`` full. Each observation carries the
timestep of the last action executed, so the server replays that merge over the chunks it sent
(``ClientQueueReplay``) and hands the policy the actions executed since the previous observation; the
policy's deferred belief update takes them, in pieces of ``n_action_steps`` with a partial last piece
(``FeedbackGuide._advance_pending``). The replay assumes a chunk reaches the client before it executes
the next action; with more latency the first actions of a chunk are off by the merge they missed.
The policy and its observer are reset whenever a client connects.

One robot client at a time: LeRobot's server keeps one observation queue and one policy for whoever calls,
so two clients would get chunks computed from each other's observations, and an old client whose server
restarted keeps streaming into a server that holds no policy for it. The fbwm server gives the session to
the client that connected last (``Ready``) and refuses every request from another peer with
``FAILED_PRECONDITION`` and what to do (a replaced client, or one from before a restart: restart it). Each
observation carries the session it arrived in, and one from an earlier session never reaches a chunk.

LeRobot stamps a chunk's first action with the observation's own timestep, an action the client has already
executed, so the client drops it and runs actions 2.. of every chunk. For fbwm the server repeats the first
action in front of the chunk whenever the client will drop that timestep (``align_chunk_to_client``): the
robot then runs the chunk the policy sampled, the window its world model was trained on.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import pickle  # nosec: LeRobot's wire format for policy instructions (read the same way as its server)
import threading
import time
from concurrent import futures
from dataclasses import asdict, dataclass
from pathlib import Path
from pprint import pformat
from typing import Any

import torch
from lerobot.async_inference.configs import PolicyServerConfig, get_aggregate_function
from torch import Tensor

from lerobot_fbwm.policy.configuration_fbwm import POLICY_TYPE


def register_async_inference() -> None:
    """Let LeRobot's policy server accept ``fbwm``: its module binds the list object, so extend it in place."""
    from lerobot.async_inference import constants

    if POLICY_TYPE not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append(POLICY_TYPE)


class ClientQueueReplay:
    """The robot client's action queue, rebuilt on the server from the chunks it sent.

    Mirrors ``RobotClient._aggregate_action_queues``: a chunk's actions at timesteps already executed are
    dropped, the others are merged into the queued action of the same timestep with the client's aggregate
    function, or queued. ``executed_until(t)`` pops the actions with timesteps <= t (an observation at
    timestep t follows the execution of action t).
    """

    def __init__(self, aggregate_fn_name: str = "weighted_average"):
        self.aggregate = get_aggregate_function(aggregate_fn_name)
        self.reset()

    def reset(self) -> None:
        self.queue: dict[int, Tensor] = {}
        self.latest = -1  # last executed timestep; the client starts at -1

    def add_chunk(self, first_timestep: int, actions: Tensor) -> None:
        for offset, action in enumerate(actions):
            timestep = first_timestep + offset
            if timestep <= self.latest:
                continue
            queued = self.queue.get(timestep)
            self.queue[timestep] = action if queued is None else self.aggregate(queued, action)

    def drops(self, timestep: int) -> bool:
        """Whether the client drops a chunk's action stamped ``timestep`` (it executed that timestep)."""
        return timestep <= self.latest

    def executed_until(self, timestep: int) -> tuple[Tensor | None, Tensor | None]:
        """(executed (k, A), upcoming (m, A)): actions run up to ``timestep`` and those still queued."""
        done = sorted(t for t in self.queue if t <= timestep)
        executed = [self.queue.pop(t) for t in done]
        # The client stamps its first observations with timestep 0 before it has executed anything.
        if timestep > 0 or done:
            self.latest = max(self.latest, timestep)
        upcoming = [self.queue[t] for t in sorted(self.queue)]
        return _stack_or_none(executed), _stack_or_none(upcoming)


def align_chunk_to_client(chunk: Tensor, first_dropped: bool) -> Tensor:
    """(B, n, A) -> (B, n + 1, A) with the first action repeated in front when the client drops the first
    timestep, so that the actions it keeps are the whole sampled chunk; unchanged otherwise."""
    return torch.cat([chunk[:, :1], chunk], dim=1) if first_dropped else chunk


def _stack_or_none(rows: list[Tensor]) -> Tensor | None:
    return torch.stack(rows) if rows else None


def _fbwm(policy: Any) -> bool:
    return getattr(policy, "name", None) == POLICY_TYPE


class StaleSessionError(RuntimeError):
    """An observation from a client session that has since been replaced reached the policy."""


# How long a refused request is held before its error, so a refused client does not spin.
REFUSED_OBSERVATION_WAIT_S = 0.2


def policy_identity(specs: Any) -> tuple:
    """What makes two clients' policy instructions load the same policy: type, checkpoint (for a local
    directory also its files' sizes and modification times, so a retrained checkpoint is reloaded),
    device, chunk length, features and renames."""
    path = Path(str(specs.pretrained_name_or_path))
    files = ()
    if path.is_dir():
        files = tuple(
            sorted((f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in path.iterdir() if f.is_file())
        )
    return (
        specs.policy_type,
        str(specs.pretrained_name_or_path),
        files,
        str(specs.device),
        specs.actions_per_chunk,
        repr(specs.lerobot_features),
        repr(sorted(getattr(specs, "rename_map", {}).items())),
    )


def release_free_heap() -> None:
    """Hand heap that was freed back to the OS (glibc ``malloc_trim``; a no-op elsewhere), around a policy
    swap. Reloading the policy at every connection raised the server's resident memory by 19 % over 23
    connections although the old policies were freed (examples/soak_serving.py); identical policies are now
    reused instead, and this keeps the rarer real reloads from accumulating freed but resident memory."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def make_server_class() -> type:
    """``FeedbackPolicyServer``, built on first use: importing LeRobot's server module creates ./logs."""
    import grpc
    from lerobot.async_inference.policy_server import PolicyServer
    from lerobot.transport import services_pb2

    class FeedbackPolicyServer(PolicyServer):
        """LeRobot's ``PolicyServer``, serving one client session at a time (the last to call ``Ready``);
        for fbwm policies it resets the observer at every connection and reports the executed actions
        (``ClientQueueReplay``) before each chunk."""

        def __init__(self, config: FeedbackPolicyServerConfig):
            super().__init__(config)
            self.replay = ClientQueueReplay(config.aggregate_fn_name)
            self._observation_timestep = 0
            self.connections = 0
            # The session: the peer that called Ready last. The lock orders session switches, policy
            # loads, enqueued observations and inference, so none straddles two sessions.
            self._session_lock = threading.RLock()
            self._session_peer: str | None = None
            self._session_since = 0.0
            self._caller = threading.local()
            self.refused: dict[str, int] = {}
            self._last_refusal_log = 0.0
            self._loaded: tuple | None = None  # policy_identity of the loaded policy
            self.policy_loads = 0

        # ---- one client session at a time ----
        def _refusal(self, peer: str) -> str | None:
            """Why a request from ``peer`` is not served (None: it is the session's client)."""
            with self._session_lock:
                session, since = self._session_peer, self._session_since
            if session is None:
                return (
                    "this policy server has no client session: it was restarted after this robot client "
                    "connected (LeRobot's robot client does not reconnect by itself). Restart the robot client."
                )
            if peer != session:
                return (
                    f"this policy server now serves the robot client at {session}, which connected "
                    f"{time.time() - since:.0f} s ago and replaced this one; this client gets no more actions. "
                    "Restart it to take the server back (one robot client per server)."
                )
            return None

        def _refuse_unless_session(self, method: str, context, wait_s: float) -> None:
            reason = self._refusal(context.peer())
            if reason is None:
                return
            self.refused[method] = self.refused.get(method, 0) + 1
            if time.monotonic() - self._last_refusal_log > 5.0:
                self._last_refusal_log = time.monotonic()
                self.logger.warning(
                    f"fbwm: refusing {method} from {context.peer()} ({sum(self.refused.values())} refused "
                    f"so far): {reason}"
                )
            time.sleep(wait_s)  # a refused client retries at once: do not let it spin
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, f"fbwm policy server: {reason}")

        def Ready(self, request, context):  # noqa: N802  (gRPC method name)
            peer = context.peer()
            with self._session_lock:
                previous = self._session_peer
                if previous is not None and previous != peer:
                    self.logger.warning(
                        f"fbwm: client {peer} replaces client {previous}, whose requests are refused from now on"
                    )
                self._session_peer, self._session_since = peer, time.time()
                response = super().Ready(request, context)
                self.connections += 1
                self.replay.reset()
                if self.policy is not None:
                    self.policy.reset()
            return response

        def SendPolicyInstructions(self, request, context):  # noqa: N802
            self._refuse_unless_session("SendPolicyInstructions", context, 0.0)
            with self._session_lock:
                identity = policy_identity(pickle.loads(request.data))  # nosec: as LeRobot's server reads it
                if self.policy is not None and self.running and identity == self._loaded:
                    # The same policy again (a reconnect, the other arm): reset it instead of reloading.
                    self.policy.reset()
                    for pipeline in (self.preprocessor, self.postprocessor):
                        pipeline.reset()
                    self.logger.info(f"fbwm: reusing the loaded policy for connection #{self.connections}")
                    response = services_pb2.Empty()
                else:
                    self.policy, self._loaded = None, None  # free the old one before loading the new one
                    release_free_heap()
                    response = super().SendPolicyInstructions(request, context)
                    if self.policy is not None:
                        self._loaded, self.policy_loads = identity, self.policy_loads + 1
                    release_free_heap()
                if _fbwm(self.policy):
                    self.policy.serve_async(repeat_current_frame=self.config.repeat_current_frame)
                    self.logger.info(
                        f"fbwm: observer reset for connection #{self.connections} "
                        f"(observations seen: {self.policy.observer.num_observed})"
                    )
            return response

        def SendObservations(self, request_iterator, context):  # noqa: N802
            self._refuse_unless_session("SendObservations", context, REFUSED_OBSERVATION_WAIT_S)
            self._caller.peer = context.peer()
            try:
                return super().SendObservations(request_iterator, context)
            finally:
                self._caller.peer = None

        def GetActions(self, request, context):  # noqa: N802
            self._refuse_unless_session("GetActions", context, self.config.obs_queue_timeout)
            return super().GetActions(request, context)

        def _enqueue_observation(self, obs) -> bool:
            with self._session_lock:
                if getattr(self._caller, "peer", None) != self._session_peer:
                    return False  # its client was replaced while the observation was uploading
                obs.fbwm_session = self.connections
                return super()._enqueue_observation(obs)

        def _predict_action_chunk(self, observation_t):
            with self._session_lock:
                session = getattr(observation_t, "fbwm_session", self.connections)
                if session != self.connections:
                    raise StaleSessionError(
                        f"observation #{observation_t.get_timestep()} of connection #{session} dropped: "
                        f"connection #{self.connections} has replaced it"
                    )
                self._observation_timestep = observation_t.get_timestep()
                return super()._predict_action_chunk(observation_t)

        def _get_action_chunk(self, observation: dict[str, Tensor]) -> Tensor:
            timestep = self._observation_timestep
            served = _fbwm(self.policy)
            if served:
                executed, upcoming = self.replay.executed_until(timestep)
                if self.config.replay_executed_actions:
                    if executed is None:  # nothing ran since the last chunk: no belief step
                        executed = torch.empty(0, self.policy.config.action_feature.shape[0])
                    self.policy.report_executed_actions(executed, upcoming)
            chunk = super()._get_action_chunk(observation)  # normalised: postprocessing comes after
            if served and self.config.align_chunks:
                chunk = align_chunk_to_client(chunk, self.replay.drops(timestep))
            self.replay.add_chunk(timestep, chunk[0])
            if served:
                observer = self.policy.observer
                self.logger.info(
                    f"fbwm: connection #{self.connections} observation {observer.num_observed} "
                    f"(timestep {timestep}) residual norm {observer.residual.norm(dim=-1).max().item():.4f}"
                )
            return chunk

    return FeedbackPolicyServer


@dataclass
class FeedbackPolicyServerConfig(PolicyServerConfig):
    """LeRobot's server flags plus the client's aggregate function, which the executed-action replay
    must share with the client."""

    # The robot client's --aggregate_fn_name (its default is weighted_average).
    aggregate_fn_name: str = "weighted_average"
    # false: the observer assumes every sampled chunk ran whole (the synchronous assumption); for comparison.
    replay_executed_actions: bool = True
    # Repeat a chunk's first action in front of it when the client will drop that timestep, so that the
    # robot runs the whole sampled chunk (false: LeRobot's stamping, actions 2.. of each chunk run).
    align_chunks: bool = True
    # The server sees one frame per chunk: condition on the current frame repeated n_obs_steps times (as at
    # an episode start) instead of on frames a chunk apart (false: LeRobot's behaviour).
    repeat_current_frame: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        get_aggregate_function(self.aggregate_fn_name)


def start_server(cfg: FeedbackPolicyServerConfig) -> Any:
    """The gRPC server with a ``FeedbackPolicyServer``, started on ``cfg.host:cfg.port``."""
    import grpc
    from lerobot.transport import services_pb2_grpc

    register_async_inference()
    policy_server = make_server_class()(cfg)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(policy_server, server)
    server.add_insecure_port(f"{cfg.host}:{cfg.port}")
    server.start()
    policy_server.logger.info(f"PolicyServer (fbwm) started on {cfg.host}:{cfg.port}")
    return server


def serve(cfg: FeedbackPolicyServerConfig) -> None:
    """Run the server until it is terminated (what LeRobot's ``policy_server.serve`` does)."""
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    logging.info(pformat(asdict(cfg)))
    start_server(cfg).wait_for_termination()


def main() -> None:
    import draccus

    serve(draccus.parse(FeedbackPolicyServerConfig))


if __name__ == "__main__":
    main()
