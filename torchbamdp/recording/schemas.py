"""Topics and JSON Schemas of torchbamdp's MCAP logs (JSON encoding; Foxglove reads both)."""

from __future__ import annotations

import json

__all__ = ["TOPICS", "SCHEMAS", "FOXGLOVE_SCHEMAS", "schema_bytes", "FORMAT_VERSION", "TUNING_TOPIC", "TUNING_SCHEMA"]

FORMAT_VERSION = "1"

_num_array = {"type": "array", "items": {"type": ["number", "null"]}}
_step = {"step": {"type": "integer", "description": "closed-loop step index t"},
         "time_s": {"type": "number", "description": "simulated time t * dt"}}


def _obj(title: str, desc: str, props: dict) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": desc,
            "type": "object", "properties": {**_step, **props}, "required": ["step", "time_s"]}


SCHEMAS = {
    "torchbamdp.TrueState": _obj("torchbamdp.TrueState", "true augmented state s_t (after the step's action)", {
        "values": _num_array, "names": {"type": "array", "items": {"type": "string"}},
        "named": {"type": "object", "additionalProperties": {"type": ["number", "null"]}},
        "physical": {"type": "object", "description": "the true physical parameters by name",
                     "additionalProperties": {"type": ["number", "null"]}}}),
    "torchbamdp.Belief": _obj("torchbamdp.Belief", "EKF belief b_t: mean, covariance (flat, row-major), diagonal", {
        "mean": _num_array, "cov": _num_array, "cov_dim": {"type": "integer"}, "cov_diagonal": _num_array,
        "std": _num_array, "names": {"type": "array", "items": {"type": "string"}},
        "update_ok": {"type": "boolean", "description": "false: the update failed (the predicted belief was "
                      "kept) or its innovation was an outlier (NIS above the chi-square 99.9% point)"},
        "named_mean": {"type": "object", "additionalProperties": {"type": ["number", "null"]}},
        "physical": {"type": "object", "description": "the physical parameters' mean and std "
                     "(Model.physical_params; differs from the state's entries under param_form='inverse')",
                     "properties": {"names": {"type": "array", "items": {"type": "string"}}, "mean": _num_array,
                                    "std": _num_array}}}),
    "torchbamdp.Action": _obj("torchbamdp.Action", "action u_t applied at step t", {
        "values": _num_array, "named": {"type": "object", "additionalProperties": {"type": ["number", "null"]}}}),
    "torchbamdp.Observation": _obj("torchbamdp.Observation", "observation o_t of the propagated state", {
        "values": _num_array, "named": {"type": "object", "additionalProperties": {"type": ["number", "null"]}}}),
    "torchbamdp.Reward": _obj("torchbamdp.Reward", "reward on the true state and on the belief mean", {
        "reward": {"type": ["number", "null"]}, "belief_reward": {"type": ["number", "null"]},
        "cumulative": {"type": ["number", "null"]}}),
    "torchbamdp.PlannerStats": _obj("torchbamdp.PlannerStats", "planner statistics of step t", {
        "planner": {"type": "string"}, "value": {"type": ["number", "null"]},
        "root_actions": _num_array, "root_action_dim": {"type": "integer"}, "root_q": _num_array,
        "root_n": _num_array, "tree_size": {"type": ["integer", "null"]}, "max_depth": {"type": ["integer", "null"]},
        "objective": {"type": ["number", "null"]}, "status": {"type": ["string", "null"]},
        "fallback": {"type": ["boolean", "null"]}}),
    "torchbamdp.Timing": _obj("torchbamdp.Timing", "wall-clock timings of step t", {
        "plan_s": {"type": "number", "description": "planning time of the whole batch"},
        "plan_s_per_trial": {"type": "number"}, "step_wall_s": {"type": "number"}}),
}

TOPICS = {
    "/true_state": "torchbamdp.TrueState",
    "/belief": "torchbamdp.Belief",
    "/action": "torchbamdp.Action",
    "/observation": "torchbamdp.Observation",
    "/reward": "torchbamdp.Reward",
    "/planner": "torchbamdp.PlannerStats",
    "/timing": "torchbamdp.Timing",
}

# Tuning logs (torchbamdp.tuning.tune): one /tuning message per optimiser step, in a file of its own.
TUNING_TOPIC = "/tuning"
TUNING_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "torchbamdp.TuningStep",
    "description": "one optimiser step of gradient-based tuning", "type": "object", "required": ["step", "time_s"],
    "properties": {
        "step": {"type": "integer", "description": "optimiser step"},
        "time_s": {"type": "number", "description": "log time: step + 1 seconds"},
        "loss": {"type": ["number", "null"], "description": "minus the mean discounted return on this step's draws"},
        "grad_norm": {"type": ["number", "null"]},
        "skipped": {"type": "boolean", "description": "true: non-finite gradient, no update"},
        "val_return": {"type": ["number", "null"], "description": "mean return on the fixed validation draws "
                                                                  "(real clip), null between evaluations"},
        "transitions": {"type": "integer", "description": "belief transitions simulated so far"},
        "wall_s": {"type": "number"},
        "params": {"type": "object", "additionalProperties": _num_array}}}

_vec3 = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}}
_quat = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_time = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_color = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_pose = {"type": "object", "properties": {"position": _vec3, "orientation": _quat}}

FOXGLOVE_SCHEMAS = {
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform", "type": "object",
        "properties": {"timestamp": _time, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
                       "translation": _vec3, "rotation": _quat}},
    "foxglove.SceneUpdate": {
        "title": "foxglove.SceneUpdate", "type": "object",
        "properties": {
            "deletions": {"type": "array", "items": {"type": "object"}},
            "entities": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": _time, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": _time, "frame_locked": {"type": "boolean"},
                "cubes": {"type": "array", "items": {"type": "object", "properties": {
                    "pose": _pose, "size": _vec3, "color": _color}}},
                "arrows": {"type": "array", "items": {"type": "object", "properties": {
                    "pose": _pose, "shaft_length": {"type": "number"}, "shaft_diameter": {"type": "number"},
                    "head_length": {"type": "number"}, "head_diameter": {"type": "number"}, "color": _color}}},
                **{k: {"type": "array", "items": {"type": "object"}} for k in (
                    "metadata", "spheres", "cylinders", "lines", "triangles", "texts", "models")}}}}}},
}


def schema_bytes(schema: dict) -> bytes:
    return json.dumps(schema, allow_nan=False).encode()
