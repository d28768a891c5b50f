"""Question/answer turns from a scene's ground truth, written as a driving VLM is taught (DriveLM-style QA,
ending with the expert's next meta-action: the chain of causation runs from what is seen to what to do).

One conversation per frame: the front-camera image, then `QUESTIONS` in a fixed order, each answered before the
next is asked, so later answers (the meta-action) can lean on earlier ones. The system prompt and the text
before the image are the planner's (`backbone.prompt`), so the image tokens' hidden states in the frozen VLM
are the same whether it is asked these questions or asked to plan.

Every answer of the shipped question set ("binned", `QUESTIONS`) is one of a small closed set (`answer_sets`),
so accuracy is exact match per question type. The "numeric" set (`QUESTION_SETS`) adds two open questions whose
answers are numbers about the frame: where the route's lane centre lies ahead, and the lead vehicle's gap and
closing speed (docs/mini-vlm.md: given these as inputs, the agent is 11.6 PDMS above the ego-status MLP). They
are asked before the meta-action, so the chain of causation runs through them.

The "slots" set asks its questions after the planner's own prompt, which ends with the scene-slot line
(`backbone.prompt.SLOT_LINE`): the meta-action answers the planner's request, the other binned questions follow.
At each slot position the model is taught one binned number about the frame (`SLOTS`: the route's lane centre
ahead and the lead vehicle), so a frozen VLM states them where the planner reads its condition, in the prompt
itself (docs/mini-vlm.md, "Scene slots").
"""
from __future__ import annotations

import itertools
import math
import re
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from diffadapter_agent.model.backbone.prompt import IMAGE_PLACEHOLDER, SYSTEM_PROMPT
from diffadapter_agent.model.backbone.slots import NO_LEAD_BIN, SLOTS, value_bin

# (question type, question text), asked in this order
QUESTIONS: Tuple[Tuple[str, str], ...] = (
    ("lead", "Is there a vehicle ahead in your lane?"),
    ("road_near", "How does the road go in the next 20 m?"),
    ("road_far", "And from 20 to 50 m ahead?"),
    ("junction", "Is there a junction ahead?"),
    ("light", "What does the traffic light ahead show?"),
    ("lanes", "How many lanes go your way, and which one are you in?"),
    ("pedestrians", "Are there pedestrians in view?"),
    ("cyclists", "Are there cyclists in view?"),
    ("stopped", "Is anything stopped in your path?"),
    ("action", "What should you do next?"),
)
QUESTION_TYPES = tuple(q for q, _ in QUESTIONS)
# open questions: their answers are numbers (`numeric_answers`), not one of a closed set
NUMERIC_QUESTIONS: Tuple[Tuple[str, str], ...] = (
    ("route", "Where is your lane's centre 5, 10, 20, 30 and 40 m ahead along your route?"),
    ("lead_numbers", "How far ahead is the vehicle in your lane, and how fast are you closing in on it?"),
)
NUMERIC_TYPES = tuple(q for q, _ in NUMERIC_QUESTIONS)
QUESTION_TEXT: Dict[str, str] = dict(QUESTIONS + NUMERIC_QUESTIONS)
# question set -> question types in the order asked ("binned" is the shipped mini-VLM's)
QUESTION_SETS: Dict[str, Tuple[str, ...]] = {
    "binned": QUESTION_TYPES,
    "numeric": QUESTION_TYPES[:-1] + NUMERIC_TYPES + QUESTION_TYPES[-1:],
    "slots": QUESTION_TYPES[-1:] + QUESTION_TYPES[:-1],  # after the planner prompt: its answer, the meta-action, first
}
# question sets asked after the planner's prompt with its scene slots (the others: after the image alone)
PLANNER_SETS = ("slots",)

def slot_bins(facts) -> List[int]:
    """The bin index of every slot (`SLOTS` order) from a `SceneFacts` with `route_ahead`."""
    if len(facts.route_ahead) == 0:
        raise ValueError(f"scene {facts.token}: the facts hold no route_ahead; scene slots need it")
    route = np.asarray(facts.route_ahead, dtype=np.float64)  # (5, 3) x, y, heading
    out = []
    for i, (_, _, kind, limit) in enumerate(SLOTS):
        if kind in ("y", "heading"):
            out.append(value_bin(kind, limit, route[i % 5, 1 if kind == "y" else 2]))
        elif facts.lead_gap is None:
            out.append(NO_LEAD_BIN)
        elif kind == "gap":
            out.append(value_bin(kind, limit, facts.lead_gap))
        else:
            speed = 0.0 if facts.lead_closing_speed is None else facts.lead_closing_speed
            out.append(value_bin(kind, limit, speed))
    return out

GAP_BINS = ((10.0, "under 10 m"), (20.0, "10 to 20 m"), (40.0, "20 to 40 m"), (math.inf, "40 to 60 m"))
JUNCTION_BINS = ((20.0, "under 20 m"), (40.0, "20 to 40 m"), (math.inf, "40 to 60 m"))
STRAIGHT_CURVATURE = 0.004  # [1/m] below: straight (radius > 250 m)
SHARP_CURVATURE = 0.015  # [1/m] above: sharply (radius < 67 m)
TURN_ANGLE = 0.5  # [rad] a junction connector turning more than this is a left / right turn
COUNT_WORDS = ("No.", "Yes, one.", "Yes, two.", "Yes, three or more.")
LONGITUDINAL = ("keep speed", "slow down", "speed up", "stop", "wait")
LATERAL = ("follow lane", "turn left", "turn right", "change lane left", "change lane right")
_LATERAL_TEXT = {"follow lane": "follow the lane", "turn left": "turn left", "turn right": "turn right",
                 "change lane left": "change to the left lane", "change lane right": "change to the right lane"}


def _bin(value: float, bins) -> str:
    return next(label for upper, label in bins if value < upper)


def road_text(heading_change: float, length: float) -> str:
    """'straight' | 'gently left' | 'sharply right' ... from a heading change [rad] over `length` [m]."""
    curvature = abs(heading_change) / length
    if curvature < STRAIGHT_CURVATURE:
        return "Straight."
    side = "left" if heading_change > 0 else "right"
    return f"{'Sharply' if curvature >= SHARP_CURVATURE else 'Gently'} {side}."


def _turn(angle: float) -> str:
    return "goes straight" if abs(angle) <= TURN_ANGLE else ("turns left" if angle > 0 else "turns right")


def answers(facts) -> Dict[str, str]:
    """Question type -> answer text of one `navsim_bridge.facts.SceneFacts`."""
    out = {}
    if facts.lead_gap is None:
        out["lead"] = "No."
    else:
        out["lead"] = (f"Yes, {_bin(facts.lead_gap, GAP_BINS)} ahead, "
                       f"{'closing in' if facts.lead_closing else 'not closing in'}.")
    out["road_near"] = road_text(facts.road_near, 20.0)
    out["road_far"] = road_text(facts.road_far, 30.0)
    if facts.junction_gap is None:
        out["junction"] = "No."
    else:
        where = "you are in it" if facts.junction_gap <= 0.0 else f"{_bin(facts.junction_gap, JUNCTION_BINS)} ahead"
        kind = "a signalised junction" if facts.signalised else "a junction"
        out["junction"] = f"Yes, {kind} {where}; your route {_turn(facts.junction_turn)}."
    if facts.junction_gap is not None and facts.signalised:
        out["light"] = "Red." if facts.light_red else "Not red."
    else:
        out["light"] = "There is none."
    out["lanes"] = ("You are inside a junction." if facts.num_lanes == 0
                    else f"{facts.num_lanes} lanes; you are in lane {facts.ego_lane} from the left.")
    out["pedestrians"] = COUNT_WORDS[min(facts.pedestrians, 3)]
    out["cyclists"] = COUNT_WORDS[min(facts.cyclists, 3)]
    if facts.stopped_gap is None:
        out["stopped"] = "No."
    else:
        what = "a stopped vehicle" if facts.stopped_kind == "vehicle" else "an obstacle"
        out["stopped"] = f"Yes, {what} {_bin(facts.stopped_gap, GAP_BINS)} ahead."
    out["action"] = f"{facts.longitudinal.capitalize()} and {_LATERAL_TEXT[facts.lateral]}."
    return out


def _signed(value: float, digits: int) -> str:
    return f"{round(float(value), digits) + 0.0:+.{digits}f}"  # + 0.0: -0.0 prints as +0.0


def numeric_answers(facts) -> Dict[str, str]:
    """Answers of `NUMERIC_QUESTIONS` from a `SceneFacts` with `route_ahead` (ego frame, + left):

    route: "y +0.0, +0.1, +0.6, +1.9, +4.1 m; heading +0.00, +0.02, +0.06, +0.13, +0.21 rad." (lateral offset of
    the route's lane centre and its heading at `navsim_bridge.facts.ROUTE_AHEAD`); lead_numbers: "None." or
    "18.4 m, closing at +2.1 m/s." (negative: pulling away)."""
    if len(facts.route_ahead) == 0:
        raise ValueError(f"scene {facts.token}: the facts hold no route_ahead; numeric answers need it")
    ys = ", ".join(_signed(pose[1], 1) for pose in facts.route_ahead)
    headings = ", ".join(_signed(pose[2], 2) for pose in facts.route_ahead)
    out = {"route": f"y {ys} m; heading {headings} rad."}
    if facts.lead_gap is None:
        out["lead_numbers"] = "None."
    else:
        speed = 0.0 if facts.lead_closing_speed is None else facts.lead_closing_speed
        out["lead_numbers"] = f"{facts.lead_gap:.1f} m, closing at {_signed(speed, 1)} m/s."
    return out


# the numbers of each numeric answer, in order, with their units: what `parse_numbers` returns and the
# evaluation's mean absolute error is reported per group of
NUMERIC_FIELDS: Dict[str, Tuple[Tuple[str, int], ...]] = {
    "route": (("lane centre y [m]", 5), ("lane centre heading [rad]", 5)),
    "lead_numbers": (("gap [m]", 1), ("closing speed [m/s]", 1)),
}
_NUMBER = re.compile(r"[+-]?\d+(?:\.\d+)?")


def parse_numbers(qtype: str, text: str) -> Optional[List[float]]:
    """The numbers of a numeric answer in `NUMERIC_FIELDS` order; [] for "None." (no lead vehicle); None when
    the text does not hold exactly that many numbers (an unreadable answer)."""
    if qtype == "lead_numbers" and text.strip() == "None.":
        return []
    values = [float(v) for v in _NUMBER.findall(text)]
    return values if len(values) == sum(n for _, n in NUMERIC_FIELDS[qtype]) else None


def answer_sets() -> Dict[str, List[str]]:
    """Every answer each question can get (for the tokenizer corpus and the docs)."""
    gaps = [label for _, label in GAP_BINS]
    sets = {
        "lead": ["No."] + [f"Yes, {g} ahead, {c}." for g in gaps for c in ("closing in", "not closing in")],
        "road_near": ["Straight."] + [f"{a} {s}." for a in ("Gently", "Sharply") for s in ("left", "right")],
        "junction": ["No."] + [f"Yes, {k} {w}; your route {t}." for k in ("a signalised junction", "a junction")
                               for w in ["you are in it"] + [f"{label} ahead" for _, label in JUNCTION_BINS]
                               for t in ("goes straight", "turns left", "turns right")],
        "light": ["There is none.", "Red.", "Not red."],
        "lanes": ["You are inside a junction."] + [f"{n} lanes; you are in lane {k} from the left."
                                                   for n in range(1, 7) for k in range(1, n + 1)],
        "pedestrians": list(COUNT_WORDS),
        "cyclists": list(COUNT_WORDS),
        "stopped": ["No."] + [f"Yes, {w} {g} ahead." for w in ("a stopped vehicle", "an obstacle") for g in gaps],
        "action": [f"{lo.capitalize()} and {_LATERAL_TEXT[la]}."
                   for lo, la in itertools.product(LONGITUDINAL, LATERAL)],
    }
    sets["road_far"] = list(sets["road_near"])
    return {q: sets[q] for q in QUESTION_TYPES}


def conversation(qa: Sequence[Tuple[str, str]],
                 prompt: Optional[str] = None) -> Tuple[str, List[Tuple[int, int, str]]]:
    """Chat text of one frame's QA, and the character spans (start, end, question type) of each answer
    (answer text plus its closing ``<|im_end|>``: what the loss is taken on).

    `prompt`: the planner's prompt (`backbone.prompt.prompt_text`, ending with the assistant header); the first
    answer then answers it, and the questions start with the second. Without it the conversation opens with the
    front camera and the first question."""
    if prompt is None:
        text = f"<|im_start|>system\n{SYSTEM_PROMPT}<|im_end|>\n<|im_start|>user\nFront camera: {IMAGE_PLACEHOLDER}\n"
    else:
        text = prompt
    spans = []
    for i, (qtype, answer) in enumerate(qa):
        if i:
            text += "<|im_start|>user\n"
        if i or prompt is None:
            text += f"{QUESTION_TEXT[qtype]}<|im_end|>\n<|im_start|>assistant\n"
        start = len(text)
        text += f"{answer}<|im_end|>"
        spans.append((start, len(text), qtype))
        text += "\n"
    return text, spans


def _question_order(questions: str) -> Tuple[str, ...]:
    if questions not in QUESTION_SETS:
        raise ValueError(f"unknown question set {questions!r}; choose one of {sorted(QUESTION_SETS)}")
    return QUESTION_SETS[questions]


def frame_qa(facts, types: Optional[Sequence[str]] = None, questions: str = "binned") -> List[Tuple[str, str]]:
    """[(question type, answer)] of one frame, in the order of the question set (optionally only `types`)."""
    order = _question_order(questions)
    ans = answers(facts)
    if any(q in NUMERIC_TYPES for q in order):
        ans.update(numeric_answers(facts))
    return [(q, ans[q]) for q in order if types is None or q in types]


def corpus(questions: str = "binned") -> List[str]:
    """Text the mini-VLM's tokenizer is trained on: every question and closed answer (the "binned" and "slots"
    sets' corpus), plus, for the "numeric" set, its questions and the shape of its answers. The slot and bin
    tokens are not learnt from text: `pretrain.model.build_tokenizer` adds them as special tokens."""
    _question_order(questions)  # a known set
    lines = [q for _, q in QUESTIONS]
    for values in answer_sets().values():
        lines.extend(values)
    if questions == "numeric":
        lines.extend(q for _, q in NUMERIC_QUESTIONS)
        lines.extend(["y +0.0, -0.1, +1.2, -3.4, +5.6 m; heading +0.00, -0.07, +0.18, -0.29, +1.39 rad.",
                      "None.", "12.3 m, closing at +4.5 m/s.", "67.8 m, closing at -9.0 m/s."])
    return lines
