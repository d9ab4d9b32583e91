"""The CityLearn 2022 challenge phases, as sites (the names the simulator's callers use).

The data types live in ``ems_site.data`` and CityLearn's files are read by ``ems_site.citylearn``
(docs/design.md section 2); a phase loads through the same site loader as a site folder.
"""

from ems_site.citylearn import (  # noqa: F401  (re-exported)
    CARBON_COLUMN,
    CSV_WEATHER_COLUMNS,
    LOAD_COLUMN,
    PHASES,
    PRICE_COLUMN,
    SIM_CALENDAR_COLUMNS,
    SOLAR_COLUMN,
    building_name,
    load_phase,
)
from ems_site.data import (  # noqa: F401  (re-exported)
    CALENDAR_COLUMNS,
    EXOGENOUS_COLUMNS,
    WEATHER_COLUMNS,
    BatterySpec,
    CommunityData,
)
from ems_site.data import SiteError as DatasetError  # noqa: F401
