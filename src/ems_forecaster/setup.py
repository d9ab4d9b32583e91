from setuptools import setup

setup(
    name="ems_forecaster",
    version="0.1.0",
    packages=["ems_forecaster"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/ems_forecaster"]),
        ("share/ems_forecaster", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description="Per-lead LightGBM + least-squares net-load forecaster node.",
    license="Apache-2.0",
    entry_points={"console_scripts": ["forecaster_node = ems_forecaster.forecaster_node:main"]},
)
