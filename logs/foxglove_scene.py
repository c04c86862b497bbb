"""The vehicle as a ``foxglove.SceneUpdate``: arms, rotors at their current tilt, thrust arrows.

Entities (all ``frame_locked``, so they move with ``/tf`` between scene messages):

* ``arms`` in frame ``body`` (FRD): a line from the centre of gravity to each rotor hub, and
  a small cube at the centre. Colour: grey, or red when the allocator's demand exceeds the
  rotors' capacity (demand ratio > 1: the wrench asked for lies outside what the vehicle can
  produce at this attitude -- the flight is outside its envelope).
* ``rotor<i>`` in frame ``rotor<i>`` (the hub, turned by the tilt alpha_i about the arm's
  tilt axis, as ``/tf`` carries it): a disc of the rotor's radius and an arrow along the
  thrust direction (-z of the rotor frame) whose length is ``arrow_m`` times the thrust ratio
  F_i / F_max. Colour: green, or red when the rotor is saturated (commanded thrust at or above
  :data:`logs.flight_data.SAT_LEVEL` of F_max).

The message follows Foxglove's ``foxglove.SceneUpdate`` definition (every field present).
"""

from __future__ import annotations

import math

import orjson as _orjson

GREY = {"r": 0.6, "g": 0.6, "b": 0.65, "a": 1.0}
RED = {"r": 0.9, "g": 0.1, "b": 0.1, "a": 1.0}
GREEN = {"r": 0.1, "g": 0.75, "b": 0.25, "a": 0.9}
DISC = {"r": 0.2, "g": 0.4, "b": 0.9, "a": 0.5}
_ID_Q = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_ORIGIN = {"x": 0.0, "y": 0.0, "z": 0.0}
#: arrow +x (Foxglove's arrow direction) turned onto -z of the rotor frame (thrust, FRD):
#: +90 deg about y
_ARROW_Q = {"x": 0.0, "y": math.sqrt(0.5), "z": 0.0, "w": math.sqrt(0.5)}
_ZERO_LIFETIME = {"sec": 0, "nsec": 0}


def _cj(c: dict) -> str:
    import json

    return json.dumps(c, separators=(",", ":"))


_COL_JSON = {False: _cj(GREY), True: _cj(RED)}
_DISC_JSON = {False: _cj(DISC), True: _cj(RED)}
_ARROW_JSON = {False: _cj(GREEN), True: _cj(RED)}


def _entity(ts: dict, frame: str, eid: str, **prims) -> dict:
    e = {
        "timestamp": ts,
        "frame_id": frame,
        "id": eid,
        "lifetime": _ZERO_LIFETIME,
        "frame_locked": True,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": [],
        "cylinders": [],
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    }
    e.update(prims)
    return e


def _num(x: float) -> str:
    """A finite float as JSON text (orjson's shortest round-trip form)."""
    return _orjson.dumps(x).decode()


class VehicleScene:
    """Builds ``/scene`` messages for one vehicle geometry.

    ``hub_positions_frd``: (4, 3) rotor hub positions [m] in FRD; ``rotor_radius_m``: disc
    radius [m]; ``arrow_m``: arrow length [m] at thrust ratio 1."""

    def __init__(self, hub_positions_frd, rotor_radius_m: float, arrow_m: float | None = None):
        self.hubs = [[float(v) for v in p] for p in hub_positions_frd]
        arm = max(math.sqrt(sum(v * v for v in p)) for p in self.hubs) or 0.2
        self.radius = float(rotor_radius_m) if rotor_radius_m > 0 else 0.3 * arm
        self.arrow_m = float(arrow_m) if arrow_m else arm
        self.arm = arm
        self._template: str | None = None

    def encoded(self, ts: dict, thrust_ratio, saturated, outside_envelope: bool) -> bytes:
        """:meth:`message` as JSON bytes, from a template made once (the flight's 10 Hz path;
        tests check it equals the encoded :meth:`message`)."""
        if self._template is None:
            self._template = self._make_template()
        col = _COL_JSON[bool(outside_envelope)]
        args = [ts["sec"], ts["nsec"], col, col]  # (arms: line and cube colours)
        for i in range(len(self.hubs)):
            r = float(thrust_ratio[i])
            r = r if math.isfinite(r) and r > 0.0 else 0.0
            sat = bool(saturated[i])
            length = max(1e-3, self.arrow_m * r)
            # (arrow, then disc; the lengths by orjson: Python's float repr costs ~20x more)
            args += [ts["sec"], ts["nsec"], _num(0.8 * length), _num(0.2 * length), _ARROW_JSON[sat], _DISC_JSON[sat]]
        return (self._template % tuple(args)).encode()

    def _make_template(self) -> str:
        import orjson

        n = len(self.hubs)
        m = self.message({"sec": "@S@", "nsec": "@N@"}, [1.0] * n, [False] * n, False)
        for e in m["entities"]:
            if e["id"] == "arms":
                e["lines"][0]["color"] = e["cubes"][0]["color"] = "@C@"
            else:
                e["cylinders"][0]["color"] = "@D@"
                a = e["arrows"][0]
                a["shaft_length"], a["head_length"], a["color"] = "@L@", "@H@", "@A@"
        t = orjson.dumps(m).decode().replace("%", "%%")
        # the order of the placeholders in the text is the order of the arguments above
        for k, spec in (('"@S@"', "%d"), ('"@N@"', "%d"), ('"@C@"', "%s"), ('"@D@"', "%s"), ('"@L@"', "%s"), ('"@H@"', "%s"), ('"@A@"', "%s")):
            t = t.replace(k, spec)
        return t

    def message(self, ts: dict, thrust_ratio, saturated, outside_envelope: bool) -> dict:
        pts = []
        for p in self.hubs:
            pts.append(dict(_ORIGIN))
            pts.append({"x": p[0], "y": p[1], "z": p[2]})
        col = RED if outside_envelope else GREY
        arms = _entity(
            ts, "body", "arms",
            lines=[{"type": 2, "pose": {"position": dict(_ORIGIN), "orientation": dict(_ID_Q)}, "thickness": 0.02 * self.arm * 5,
                    "scale_invariant": False, "points": pts, "color": col, "colors": [], "indices": []}],
            cubes=[{"pose": {"position": dict(_ORIGIN), "orientation": dict(_ID_Q)},
                    "size": {"x": 0.3 * self.arm, "y": 0.3 * self.arm, "z": 0.12 * self.arm}, "color": col}],
        )
        ents = [arms]
        for i in range(len(self.hubs)):
            r = float(thrust_ratio[i])
            r = r if math.isfinite(r) and r > 0.0 else 0.0
            sat = bool(saturated[i])
            length = max(1e-3, self.arrow_m * r)
            ents.append(_entity(
                ts, f"rotor{i + 1}", f"rotor{i + 1}",
                cylinders=[{"pose": {"position": dict(_ORIGIN), "orientation": dict(_ID_Q)},
                            "size": {"x": 2 * self.radius, "y": 2 * self.radius, "z": 0.01}, "bottom_scale": 1.0, "top_scale": 1.0,
                            "color": RED if sat else DISC}],
                arrows=[{"pose": {"position": dict(_ORIGIN), "orientation": dict(_ARROW_Q)}, "shaft_length": 0.8 * length,
                         "shaft_diameter": 0.03 * self.arrow_m, "head_length": 0.2 * length, "head_diameter": 0.07 * self.arrow_m,
                         "color": RED if sat else GREEN}],
            ))
        return {"deletions": [], "entities": ents}
