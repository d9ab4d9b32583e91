from setuptools import setup

setup(
    name="ems_core",
    version="0.1.0",
    packages=["ems_core"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/ems_core"]),
        ("share/ems_core", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description="The EMS contract: plans, the re-plan schedule, statuses, topics, QoS, node spin.",
    license="Apache-2.0",
)
