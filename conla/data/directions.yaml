# Direction keywords for ConLA's (verb, direction) action classes (conla/data/labeling.py).
#
# Manually constructed dictionary: phrase -> canonical direction.
#
# * Keys are matched against the normalized instruction (lowercase ASCII words), looking only at the
#   words after the main verb. Articles ("the", "a", "an") are ignored on both sides, so
#   "to the left of" also matches "to left of", and "from bottom to top" matches
#   "from the bottom to the top".
# * The longest phrase starting at a word wins ("in front of" beats "in"; "front to left" beats
#   "front"); the first phrase found after the verb decides the direction.
# * The value "none" marks a NON-directional phrase: it is consumed (so the shorter directional keys
#   inside it do not fire, e.g. "in half" in "fold cloth in half") and the search goes on after it.
# * QUOTE "on", "off", "yes", "no", "y", "n", "true", "false": YAML 1.1 reads them as booleans.
#   load_directions() rejects non-string keys and values with a message naming this file.
# * Canonical directions: left right up down forward backward toward away together apart into onto
#   out off over under upright upside-down front behind beside between across along through around
#   sideways clockwise counterclockwise up-left up-right down-left down-right.

# --- horizontal, in the image plane -------------------------------------------------------------
left: left
leftward: left
leftwards: left
to the left: left
to the left of: left
to the left side: left
towards the left: left
toward the left: left
right to left: left
from right to left: left
front to left: left
right: right
rightward: right
rightwards: right
to the right: right
to the right of: right
to the right side: right
towards the right: right
toward the right: right
left to right: right
from left to right: right
front to right: right
sideways: sideways

# --- vertical -----------------------------------------------------------------------------------
up: up
upward: up
upwards: up
to the top: up
bottom to top: up
from bottom to top: up
in the air: up
into the air: up
down: down
downward: down
downwards: down
to the bottom: down
top to bottom: down
from top to bottom: down
upright: upright
upside down: upside-down

# --- diagonals (folding / sweeping cloth) -------------------------------------------------------
bottom left to top right: up-right
from bottom left to top right: up-right
bottom right to top left: up-left
from bottom right to top left: up-left
top left to bottom right: down-right
from top left to bottom right: down-right
top right to bottom left: down-left
from top right to bottom left: down-left

# --- depth / relative to the camera -------------------------------------------------------------
forward: forward
forwards: forward
ahead: forward
to the front: forward
back to front: forward
backward: backward
backwards: backward
back: backward
to the back: backward
front to back: backward
toward: toward
towards: toward
toward the camera: toward
towards the camera: toward
closer to: toward
closer to the camera: toward
away: away
away from: away
away from the camera: away
further from: away
further away from: away

# --- two objects ---------------------------------------------------------------------------------
together: together
closer to each other: together
closer together: together
towards each other: together
toward each other: together
apart: apart
away from each other: apart

# --- containment / support -----------------------------------------------------------------------
into: into
in: into
inside: into
inside of: into
"on": onto
onto: onto
on top: onto
on top of: onto
upon: onto
out: out
out of: out
outside: out
outside of: out
"off": "off"
off of: "off"

# --- spatial relations ---------------------------------------------------------------------------
over: over
above: over
under: under
underneath: under
beneath: under
below: under
in front of: front
behind: behind
behind of: behind
next to: beside
beside: beside
near: beside
alongside: beside
right next to: beside
between: between
across: across
along: along
through: through
around: around
round: around
clockwise: clockwise
counterclockwise: counterclockwise
counter clockwise: counterclockwise
anticlockwise: counterclockwise
anti clockwise: counterclockwise

# --- non-directional phrases that contain direction words ----------------------------------------
in half: none
into half: none
in two: none
into two: none
into pieces: none
into two pieces: none
in pieces: none
in place: none
right away: none
right out: out
on its side: none
# "a lid with a coin on it", "a bowl with something in it": the state of the object, not a motion
on it: none
in it: none
in the eyes of the robot: none
