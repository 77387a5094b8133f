"""Chat messages of the first pass and of a refinement round.

First pass: a system message (the task and the reply format), then one user message with the instruction,
the pose, the assistant's stage hint, a short history of past positions, the optional safety notice, and the
five views, each a text label ("front view:") followed by an `image_url` part holding a PNG data URL.
Refinement round r: the first-pass messages, the plan under review as the assistant's reply
(`{"x": .., "y": .., "z": ..}`), and the paper's self-reflective prompt quoting it:
"Wait, let's reconsider. An initial plan was to move towards [x, y, z]. Based on the instruction and the
current view, re-evaluate and give a better plan."

Frames: the reply is a body-frame waypoint relative to the UAV, metres: x forward (the heading), y right,
z up, the instruction's own convention ("your front as the x-axis and your right as the y-axis"), which
`ttsjax.sim.frames` calls the instruction frame (`instruction_to_world` / `world_to_instruction`).
Numbers in prompts are rounded to 0.01 m / 0.1 degree, so a prompt (and its record key) is reproducible.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math

import numpy as np

from ttsjax.sim.depth import VIEW_NAMES

SYSTEM = ("You pilot a UAV in a city to find a target object described by the instruction. You see five "
          "camera views (front, left, right, rear, down), each labelled. Give the next waypoint relative to "
          "the UAV in metres, body frame: x forward, y right, z up. A decision usually moves 5 to 15 m. "
          'Reply with JSON only: {"x": <number>, "y": <number>, "z": <number>}.')
SAFETY_NOTICE = ("Safety notice: keep clear of buildings, trees and poles, and do not descend unless the target "
                 "is below you: UAVs tend to fly downward and crash.")
REFINE = ("Wait, let's reconsider. An initial plan was to move towards [{x:.2f}, {y:.2f}, {z:.2f}]. Based on the "
          "instruction and the current view, re-evaluate and give a better plan. "
          'Reply with JSON only: {{"x": <number>, "y": <number>, "z": <number>}}.')


def image_part(png: bytes) -> dict:
    return {"type": "image_url", "image_url": {"url": "data:image/png;base64," + base64.b64encode(png).decode()}}


def first_messages(instruction: str, position, yaw: float, step: int, hint: str, history, pngs,
                   safety_notice: bool = True) -> list:
    """The first-pass messages. history: past positions (oldest first, world metres); pngs: 5 PNG bytes (None:
    no images, used by a replay that matches calls without rebuilding requests)."""
    p = np.asarray(position, np.float64)
    lines = [instruction.strip(),
             f"Current position (world frame, metres): x={p[0]:.2f}, y={p[1]:.2f}, z={p[2]:.2f} "
             f"(altitude {p[2]:.2f} m). Heading: {math.degrees(float(yaw)) % 360:.1f} degrees.",
             f"Decision step: {int(step)}."]
    if hint and hint != "none":
        lines.append(f"Assistant hint: {hint}.")
    if len(history):
        hist = "; ".join(f"({h[0]:.2f}, {h[1]:.2f}, {h[2]:.2f})" for h in history)
        lines.append(f"Previous positions (oldest first): {hist}.")
    if safety_notice:
        lines.append(SAFETY_NOTICE)
    content = [{"type": "text", "text": "\n".join(lines)}]
    for name, png in zip(VIEW_NAMES, pngs, strict=True) if pngs is not None else ():
        content.append({"type": "text", "text": f"{name} view:"})
        content.append(image_part(png))
    return [{"role": "system", "content": SYSTEM}, {"role": "user", "content": content}]


def refine_messages(first: list, plan_body) -> list:
    """Refinement messages: `first` + the plan under review (body frame) + the self-reflective prompt."""
    x, y, z = (float(v) for v in plan_body)
    plan = json.dumps({"x": round(x, 2), "y": round(y, 2), "z": round(z, 2)})
    return first + [{"role": "assistant", "content": plan},
                    {"role": "user", "content": REFINE.format(x=x, y=y, z=z)}]


def canonical_messages(messages: list) -> list:
    """The messages with each image data URL replaced by "sha256:<hex of the image bytes>" (record keys)."""
    out = []
    for m in messages:
        content = m["content"]
        if isinstance(content, list):
            parts = []
            for part in content:
                if part.get("type") == "image_url":
                    url = part["image_url"]["url"]
                    raw = base64.b64decode(url.split(",", 1)[1]) if url.startswith("data:") else url.encode()
                    part = {"type": "image_url", "image_url": {"url": "sha256:" + hashlib.sha256(raw).hexdigest()}}
                parts.append(part)
            content = parts
        out.append({"role": m["role"], "content": content})
    return out
