"""Parsing the instructions of the simulator's tasks."""

import pytest

from ctrl_world_ros.policies.instructions import parse_instruction, ParsedInstruction
from ctrl_world_ros.sim.tasks import SIDES, SIZES as SIZE_WORDS, TASKS
from ctrl_world_ros.sim.vocabulary import NOVEL_BLOCK_COLORS


@pytest.mark.parametrize('task', sorted(TASKS))
def test_parse_every_template(task):
    for template in TASKS[task].templates:
        for target, goal in (('red', 'blue'), ('yellow', 'green')):
            for relation in {'pick_place_spatial': SIDES,
                             'pick_place_size': SIZE_WORDS}.get(task, ('',)):
                text = template.format(target=target, goal=goal, side=relation, size=relation)
                parsed = parse_instruction(text)
                # pick_place_unseen's instructions are pick_place's with a novel colour.
                expected = 'pick_place' if task == 'pick_place_unseen' else task
                assert parsed.task == expected and parsed.relation == relation
                assert parsed.target == ('' if task == 'pick_place_spatial' else target)
                if task == 'stack':
                    assert parsed.goal == 'block' and parsed.goal_color == goal
                    assert parsed.goal_name == goal
                else:
                    assert parsed.goal_name == {'place_on_towel': 'towel',
                                                'push_to_region': 'region'}.get(task, 'bowl')
    assert parse_instruction('  Put the RED block   in the bowl. ').target == 'red'


def test_parse_referring_and_novel_colour_instructions():
    assert parse_instruction('Put the block on the LEFT in the bowl.') == ParsedInstruction(
        'pick_place_spatial', '', 'bowl', 'white', 'left')
    assert parse_instruction('pick up the smaller green block and put it in the bowl') == (
        ParsedInstruction('pick_place_size', 'green', 'bowl', 'white', 'smaller'))
    for color in NOVEL_BLOCK_COLORS:
        parsed = parse_instruction(f'put the {color} block in the bowl')
        assert parsed == ParsedInstruction('pick_place_unseen', color, 'bowl', 'white')
    # Only the two sides and the two sizes are references.
    with pytest.raises(ValueError, match='matches no task template'):
        parse_instruction('put the block on the top in the bowl')
    with pytest.raises(ValueError, match="unknown colour 'pink'"):
        parse_instruction('put the larger pink block in the bowl')


def test_parse_rejects_unknown_instructions():
    with pytest.raises(ValueError, match='matches no task template'):
        parse_instruction('wave at the camera')
    with pytest.raises(ValueError, match="unknown colour 'pink'"):
        parse_instruction('put the pink block in the bowl')
