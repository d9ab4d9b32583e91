from glob import glob

from setuptools import setup

setup(
    name="ems_gateway",
    version="0.1.0",
    packages=["ems_gateway"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/ems_gateway"]),
        ("share/ems_gateway", ["package.xml"]),
        ("share/ems_gateway/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description=(
        "Building gateway community node: Modbus TCP meter and battery, safety envelope, MCAP log."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "gateway_node = ems_gateway.gateway_node:main",
            "sim_device = ems_gateway.sim_device:main",
            "gateway_lifecycle = ems_gateway.gateway_lifecycle:main",
            "sunspec_sim = ems_gateway.sunspec_sim:main",
            "commission = ems_gateway.commission:main",
        ]
    },
)
