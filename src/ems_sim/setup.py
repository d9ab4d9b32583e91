from setuptools import setup

setup(
    name="ems_sim",
    version="0.1.0",
    packages=["ems_sim"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/ems_sim"]),
        ("share/ems_sim", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description=(
        "Simulated CityLearn 2022 community with CityLearn 1.8.0 battery physics, clock master "
        "and MCAP recorder."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "community_node = ems_sim.community_node:main",
            "bag_player = ems_sim.bag_player:main",
        ]
    },
)
