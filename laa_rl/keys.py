"""Tensordict keys and the timing contract shared by every layer of laa-rl.

This module is the bottom of the import graph: it imports nothing from laa_rl, and every
layer (systems, network transforms, age transforms, estimators, training, evaluation)
names its keys through it, so a key is spelled in exactly one place.

Timing contract (one env step is one slot)
------------------------------------------
* Slot ``t = 0`` is the reset. The system draws ``x(0)``; the measurement is
  ``y(0) = [x(0), 0]`` (no control has been applied yet). No packet is generated at
  ``t = 0``: the estimator starts with ``y~(0) = y(0)``, stamp 0, age 0 for every group
  (the paper's "initialize y~(1), Delta(1)").
* ``env.step`` at slot ``t`` applies the action ``u(t)`` found in the root tensordict; the
  system moves to ``x(t+1)`` and the measurement becomes ``y(t+1) = [x(t+1), u(t)]``: it
  carries the control that moved the system into the current state.
* Inside slot ``t+1``, in this order:

  1. **arrival**: with probability ``p`` the packet ``(y(t+1), stamp t+1)`` joins the tail
     of the FCFS queue (infinite buffer, nothing is ever dropped);
  2. **service**: if the queue is not empty, its head completes service with probability
     ``q`` and is delivered in this slot. A packet that arrives to an empty queue can thus
     be delivered in its own slot, with age 0. At most one packet is delivered per slot;
     the next packet starts service in the following slot. Service times are therefore
     geometric on {1, 2, ...} slots.
  3. **age**: if a packet was delivered, ``y~`` becomes its payload and ``U`` its stamp;
     the age is ``Delta(t+1) = (t+1) - U``. Otherwise ``y~`` is held and the age grows by 1.

* Under this convention the long-run mean true age of the discrete-time FCFS Geo/Geo/1
  queue is (``laa_rl.network.average_age``)::

      Delta_bar(p, q) = 1/p + 1/q - 2 + p**2 (1 - q) / (q**2 (q - p)),   0 < p < q <= 1.

Measurement layout
------------------
``measurement[..., :target_dim]`` is the state part (the estimated components) and
``measurement[..., target_dim:]`` the control part. Ages are per group:
``age[..., 0]`` for the state part, ``age[..., 1]`` for the control part.
"""

from __future__ import annotations

# --- system (EnvBase) ------------------------------------------------------------------
MEASUREMENT = "measurement"  # y(t) = [x_est(t), u(t-1)], float [*B, measurement_dim]
STATE = "state"  # full physical state x(t), float [*B, state_dim]
ACTION = "action"  # control u(t) applied at slot t
# int64 [*B, 1], age of the action applied over ActionNetworkTransform's network (slots)
ACTION_AGE = "action_age"

# --- network (NetworkTransform) --------------------------------------------------------
SLOT = "slot"  # int64 [*B, 1], t; 0 at reset
DELIVERED = "delivered"  # bool [*B, 1], a packet completed service in this slot
DELIVERED_MEASUREMENT = "delivered_measurement"  # payload of that packet (else zeros)
DELIVERED_STAMP = "delivered_stamp"  # int64 [*B, 1], its stamp (else -1)
QUEUE_LENGTH = "queue_length"  # int64 [*B, 1], packets waiting or in service after the slot
NETWORK_P = "network_p"  # float [*B, 1], arrival probability of this episode
NETWORK_Q = "network_q"  # float [*B, 1], service probability of this episode
NETWORK_DROPPED = "network_dropped"  # int64 [*B, 1], packets the discipline dropped so far
NETWORK_LOST = "network_lost"  # int64 [*B, 1], packets erased on the link so far

# --- age (AgeTransform) ----------------------------------------------------------------
RECEIVED = "received"  # bool [*B, 1], y~ was refreshed by a delivered packet this slot
# bool [*B, 1], the delivered packet is fresher than y~ (its stamp larger than the held
# one); a delivered packet that is not fresh (out of order) updates nothing
FRESH = "fresh"
RECEIVED_MEASUREMENT = "received_measurement"  # y~(t), float [*B, measurement_dim]
RECEIVED_STAMP = "received_stamp"  # int64 [*B, 2], U_t per group (state, control)
AGE = "age"  # true age Delta(t) per group, float [*B, 2]
# noisy age, float [*B, 2]: per packet (default), the received packet's delay D estimated
# once as D * U(0, 2) + N(0, (0.1 D)^2), then + 1 a slot; per slot, Delta(t) redrawn so
NOISY_AGE = "noisy_age"
NOISY_AGE_OFFSET = "noisy_age_offset"  # per-packet state: noisy_age - age, float [*B, 2]
#: the age keys a run may read (estimator.age_key, eval.age_keys): the true and the noisy age
AGE_KEYS = (AGE, NOISY_AGE)
#: how the noisy age is drawn (age.noisy_age_model, eval.noisy_age_model): the received
#: packet's delay estimated once (per packet), or the age redrawn every slot (per slot)
NOISY_AGE_MODELS = ("per_packet", "per_slot")

# --- episode bookkeeping (torchrl.envs.InitTracker) -------------------------------------
IS_INIT = "is_init"  # bool [*B, 1], first slot of an episode

# --- estimators ------------------------------------------------------------------------
ESTIMATE = "estimate"  # y^(t), float [*B, target_dim]
