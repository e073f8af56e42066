"""The scripted LIBERO expert's skills, one module each; ``libero_expert.ScriptedExpert`` sequences them.

    geometry     the hand's dimensions, rotations, the wrist's reachable turn
    controller   the OSC_POSE servo (``move``, ``gripper``) every skill is built from, and the expert's log
    scene        obstacle / support / path-height queries on the privileged point clouds
    grasp        top-down grasp planning (pinch, rim);  grasp_parts: handles of wide closed objects
    pick         grasp and lift, checking the object came along
    place        pick-and-place: carry, find the support, set down (spots shared on a crowded site)
    push         slide a plate, or clear an object from under a drawer
    drawer       open / close a drawer by its handle
    knob         turn a stove's knob on
    door         an enclosure's hinged door: find it and the opening, swing it shut
    insert       put a mug into the microwave by its handle

A skill is a generator ``skill(ex, *args)`` of 7-d OSC_POSE actions, ``ex`` being the expert (a
``Controller``); it plans from ``ex.pf()`` and re-reads the state every step.
"""
