"""Question/answer turns from a scene's ground truth, written as a driving VLM is taught (DriveLM-style QA,
ending with the expert's next meta-action: the chain of causation runs from what is seen to what to do).

One conversation per frame: the front-camera image, then `QUESTIONS` in a fixed order, each answered before the
next is asked, so later answers (the meta-action) can lean on earlier ones. The system prompt and the text
before the image are the planner's (`backbone.prompt`), so the image tokens' hidden states in the frozen VLM
are the same whether it is asked these questions or asked to plan.

Every answer is one of a small closed set (`ANSWER_SETS`), so accuracy is exact match per question type.
"""
from __future__ import annotations

import itertools
import math
from typing import Dict, List, Optional, Sequence, Tuple

from diffadapter_agent.model.backbone.prompt import IMAGE_PLACEHOLDER, SYSTEM_PROMPT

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
        "action": [f"{lo.capitalize()} and {_LATERAL_TEXT[la]}." for lo, la in itertools.product(LONGITUDINAL, LATERAL)],
    }
    sets["road_far"] = list(sets["road_near"])
    return {q: sets[q] for q in QUESTION_TYPES}


def conversation(qa: Sequence[Tuple[str, str]]) -> Tuple[str, List[Tuple[int, int, str]]]:
    """Chat text of one frame's QA, and the character spans (start, end, question type) of each answer
    (answer text plus its closing ``<|im_end|>``: what the loss is taken on)."""
    text = f"<|im_start|>system\n{SYSTEM_PROMPT}<|im_end|>\n<|im_start|>user\nFront camera: {IMAGE_PLACEHOLDER}\n"
    spans = []
    texts = dict(QUESTIONS)
    for i, (qtype, answer) in enumerate(qa):
        if i:
            text += "<|im_start|>user\n"
        text += f"{texts[qtype]}<|im_end|>\n<|im_start|>assistant\n"
        start = len(text)
        text += f"{answer}<|im_end|>"
        spans.append((start, len(text), qtype))
        text += "\n"
    return text, spans


def frame_qa(facts, types: Optional[Sequence[str]] = None) -> List[Tuple[str, str]]:
    """[(question type, answer)] of one frame, in `QUESTIONS` order (optionally only `types`)."""
    ans = answers(facts)
    return [(q, ans[q]) for q in QUESTION_TYPES if types is None or q in types]


def corpus() -> List[str]:
    """Text the mini-VLM's tokenizer is trained on: every question, every answer, and planner prompts."""
    lines = [q for _, q in QUESTIONS]
    for values in answer_sets().values():
        lines.extend(values)
    return lines
