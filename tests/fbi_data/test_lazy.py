"""Lazy package exports: the public names resolve on first use, and a submodule never shadows its export."""

from __future__ import annotations

import inspect


def test_an_export_named_like_its_submodule_stays_the_export():
    import fbi_data.replay.plan  # noqa: F401  (sets the package attribute 'plan', as any import of it does)
    import fbi_data.replay.run  # noqa: F401
    from fbi_data.replay import plan, replay

    assert inspect.isfunction(plan) and plan.__module__ == "fbi_data.replay.plan"
    assert inspect.isfunction(replay) and replay.__module__ == "fbi_data.replay.run"


def test_every_public_name_resolves_and_dir_lists_it():
    import fbi_data.contact
    import fbi_data.dataset
    import fbi_data.replay
    import fbi_data.trajectory
    import fbi_data.vision

    for package in (fbi_data.contact, fbi_data.dataset, fbi_data.replay, fbi_data.trajectory, fbi_data.vision):
        for name in package.__all__:
            assert getattr(package, name) is not None and name in dir(package), (package.__name__, name)
    from fbi_data.contact.link_contact import LinkContactConfig
    from fbi_data.replay.executors import EXECUTORS

    assert LinkContactConfig is fbi_data.contact.LinkContactConfig and EXECUTORS == ("process", "ray")
