"""controller.cycle.find_part: the region a step picks or places on, by label, by stack, or the
same part found again near where an earlier acquisition put it."""
import pytest

from controller.cycle import CycleContext, RobotPart, StepError, find_part


def part(label, x, y, score=0.9, radius=20.0):
    return RobotPart(label, x, y, 0.0, radius, 10.0, score=score)


def test_the_best_scoring_region_of_the_label():
    parts = [part("a", 0, 0, 0.8), part("a", 100, 0, 0.95), part("b", 50, 50)]
    assert find_part(parts, "a", "pick") is parts[1]
    with pytest.raises(StepError, match="pick part 'c' is not in the image"):
        find_part(parts, "c", "pick")


def test_near_finds_the_same_part_again_rather_than_the_best_scoring():
    parts = [part("a", 0, 0, 0.8), part("a", 100, 0, 0.95)]
    assert find_part(parts, "a", "pick", near=(1.0, -1.0)) is parts[0]


def test_a_label_on_top_of_a_stack_is_found_there_near_or_not():
    """A placed on B earlier in the cycle: the camera sees the stack as another part."""
    ctx = CycleContext()
    b, a = part("b", 200, 0, radius=30.0), part("a", 300, 0)
    ctx.placed(a, b)  # a now lies on b, at (200, 0)
    parts = [part("b", 201, 0, 0.7), part("c", 0, 0)]  # the stack, seen as b
    assert find_part(parts, "a", "pick", ctx) is parts[0]
    assert find_part(parts, "a", "pick", ctx, near=(200.0, 0.0)) is parts[0]
    with pytest.raises(StepError):
        find_part(parts, "a", "pick", ctx, exclude=parts[0])
