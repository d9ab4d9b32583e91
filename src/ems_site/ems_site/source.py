"""Which data a run reads: a site folder, else a CityLearn 2022 phase (one owner of the rule)."""

from __future__ import annotations

from .data import CommunityData


def building_list(text) -> list[str] | None:
    """The ``buildings`` setting as a list of ids, or None for every building."""
    return [b.strip() for b in str(text or "").split(",") if b.strip()] or None


def community_data(site="", phase="3", buildings=None) -> CommunityData:
    """The run's data: ``site`` (a folder, docs/site-format.md) if given, else the phase."""
    if isinstance(buildings, str) or buildings is None:
        buildings = building_list(buildings)
    if str(site or "").strip():
        from .loader import load_site

        return load_site(str(site).strip(), buildings)
    from .citylearn import load_phase

    return load_phase(phase, buildings)


def step_minutes(params) -> int:
    """The control step of the run's data in minutes (a site's own; a phase's 60)."""
    site = str(params.get("site", "") or "").strip()
    if not site:
        return 60
    from .format import read

    return read(site).step_minutes


def forecaster(params) -> str:
    """Which model forecasts the run's data: "global", or "blend" (docs/site-format.md)."""
    site = str(params.get("site", "") or "").strip()
    if not site:
        return "global"
    from .format import read

    return read(site).forecaster


def of_params(params) -> CommunityData:
    """The data a run's settings (``ems_core.settings.DATA_KEYS``) name: the site or phase, its
    ``buildings``, tiled to ``district`` buildings when that is set (``ems_site.district``).
    """
    data = community_data(
        params.get("site", ""), params.get("phase", "3"), params.get("buildings")
    )
    n = int(params.get("district", 0) or 0)
    if n:
        from .district import tile

        data = tile(data, n, int(params.get("seed", 0) or 0))
    return data
