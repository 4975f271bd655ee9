"""A plugin with a misspelled hook: the plugin manager must refuse it."""

from microalign.engine import hookimpl


@hookimpl
def microalign_register_step(register) -> None:  # type: ignore[no-untyped-def]  # 'steps' misspelled
    pass
