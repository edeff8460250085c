"""`none` backends: stages that leave the scene as it is (refine, physics, background)."""


def none(state, ctx) -> dict:
    return {}
