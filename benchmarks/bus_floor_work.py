"""The per-robot work of ``bench_bus_floor``: bare payloads of the runtime's wire sizes, or what a
runtime robot computes per step (the validating codec, the nominal flocking law, one agent step).
"""

from __future__ import annotations

import struct
import time

import numpy as np

from physics_server.observation import ACTIVE_CHANNEL
from swarm_runtime import codec
from swarm_runtime.controllers import NominalFlocking
from swarm_runtime.wire_spec import WireSpec

STEP = struct.Struct("<i")
RUN_HASH = codec.run_hash("bus-floor")
WIRE = WireSpec.default()  # the widths of swarm-run's messages


def ring_neighbours(me: int, n: int, degree: int) -> list[int]:
    """A ring lattice of ``degree`` (even) neighbours: the mean degree of the runtime's small world."""
    return sorted({(me + d) % n for k in range(1, degree // 2 + 1) for d in (k, -k)} - {me})


class BareWork:
    """Prebuilt payloads of the runtime's wire sizes, the step number in their first 4 bytes; no
    decoding, no controller, no agent."""

    def __init__(self, me: int, n: int, neighbours: list[int]) -> None:
        sample = RealWork.sample_messages(me, neighbours)
        self.sizes = {kind: len(b) for kind, b in sample.items()}

    def _payload(self, kind: str, step: int) -> bytes:
        return STEP.pack(step) + bytes(self.sizes[kind] - STEP.size)

    def state(self, step: int) -> bytes:
        return self._payload("state", step)

    def step_of(self, kind: str, payload: bytes) -> int:
        return STEP.unpack_from(payload)[0]

    def command(self, state: bytes) -> tuple[int, bytes]:
        step = self.step_of("state", state)
        return step, self._payload("cmd", step)

    def think(self, step: int, memories: dict) -> tuple[bytes, bytes]:
        return self._payload("mem", step), self._payload("pred", step)


class RealWork:
    """What a runtime robot computes per step, without its runtime around it: the real codec
    (validating decode, encode), the nominal flocking law and one agent step + prediction (batch 1,
    an untrained agent built before the fork, as ``swarm-run`` does)."""

    agent = None  # built in the parent, shared by fork

    def __init__(self, me: int, n: int, neighbours: list[int]) -> None:
        import torch

        torch.set_num_threads(1)
        self.torch, self.me, self.n, self.neighbours = torch, me, n, neighbours
        self.controller = NominalFlocking()
        self.obs = self.sample_obs()
        self.obs_t = torch.zeros(1, 1, WIRE.obs_width)
        self.nbar_t, self.h = torch.zeros(1, 1, WIRE.memory_width), torch.zeros(1, 1, WIRE.memory_width)
        self.obs_t.view(-1).numpy()[:] = self.obs
        self.state_rng = np.random.default_rng(me)

    @staticmethod
    def sample_obs() -> np.ndarray:
        obs = np.full(WIRE.obs_width, 0.1, dtype=np.float32)
        obs[ACTIVE_CHANNEL] = 1.0  # active
        return obs

    @staticmethod
    def sample_messages(me: int, neighbours: list[int]) -> dict[str, bytes]:
        """One message of each kind as the runtime encodes it (for the bare payload sizes)."""
        k, obs = len(neighbours), RealWork.sample_obs()
        offsets = np.full((k, 2), 0.05, dtype=np.float32)
        return {"state": codec.encode_state(RUN_HASH, me, 0, 0, obs, neighbours, offsets, offsets, offsets[:2],
                                            neighbours, False, spec=WIRE),
                "cmd": codec.encode_command(RUN_HASH, me, 0, 0, np.zeros(2, dtype=np.float32), True),
                "mem": codec.encode_memory(RUN_HASH, me, 0, 0, time.time_ns(),
                                           np.zeros(WIRE.memory_width, dtype=np.float32), spec=WIRE),
                "pred": codec.encode_prediction(RUN_HASH, me, 0, 0, np.zeros(WIRE.z_shape, dtype=np.float32), obs,
                                                neighbours, neighbours, np.zeros(WIRE.memory_width, dtype=np.float32),
                                                spec=WIRE)}

    def step_of(self, kind: str, payload: bytes) -> int:
        if kind == "cmd":
            return codec.decode_command(payload, RUN_HASH, self.n).step
        decode = {"mem": codec.decode_memory, "state": codec.decode_state}[kind]
        return decode(payload, RUN_HASH, self.n, spec=WIRE).step

    def state(self, step: int) -> bytes:
        """(Server side) the state of robot ``self.me`` at ``step``: small random offsets."""
        k = len(self.neighbours)
        offsets = self.state_rng.uniform(-0.1, 0.1, (3, k, 2)).astype(np.float32)
        return codec.encode_state(RUN_HASH, self.me, 0, step, self.obs, self.neighbours, offsets[0], offsets[1],
                                  offsets[2, :2], self.neighbours, False, spec=WIRE)

    def command(self, state: bytes) -> tuple[int, bytes]:
        """The state's step and the command for it (the state is kept for ``think``)."""
        self.st = st = codec.decode_state(state, RUN_HASH, self.n, spec=WIRE)
        acc = self.controller.command(st)
        return st.step, codec.encode_command(RUN_HASH, self.me, st.episode, st.step, acc, True)

    def think(self, step: int, memories: dict) -> tuple[bytes, bytes]:
        torch, st = self.torch, self.st
        if memories:
            self.nbar_t.view(-1).numpy()[:] = np.mean([memories[j] for j in self.neighbours], axis=0)
        with torch.inference_mode():
            self.h = self.agent.step(self.obs_t, self.nbar_t, self.h)  # [1, 1, 64]
            z_hat = self.agent.predict_collective(self.h)  # [1, 1, 2, 17, 65]
        h_np = self.h.view(-1).numpy()
        return (codec.encode_memory(RUN_HASH, self.me, 0, step, time.time_ns(), h_np, spec=WIRE),
                codec.encode_prediction(RUN_HASH, self.me, 0, step, z_hat.numpy(), st.obs, st.neighbors,
                                        st.neighbors, h_np, spec=WIRE))


WORK = {"bare": BareWork, "real": RealWork}
