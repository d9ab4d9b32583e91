from glob import glob

from setuptools import setup

setup(
    name="ems_bringup",
    version="0.1.0",
    packages=["ems_bringup"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/ems_bringup"]),
        ("share/ems_bringup", ["package.xml"]),
        ("share/ems_bringup/config", glob("config/*")),
        ("share/ems_bringup/launch", glob("launch/*")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description="The ems command, params YAML and launch file of the EMS graph.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "ems = ems_bringup.cli:main",
            "live_view_node = ems_bringup.live_view_node:main",
        ]
    },
)
