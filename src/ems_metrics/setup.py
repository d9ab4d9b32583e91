from setuptools import setup

setup(
    name="ems_metrics",
    version="0.1.0",
    packages=["ems_metrics"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/ems_metrics"]),
        ("share/ems_metrics", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description="Online forecast metrics and CityLearn 2022 KPIs node.",
    license="Apache-2.0",
    entry_points={"console_scripts": ["metrics_node = ems_metrics.metrics_node:main"]},
)
