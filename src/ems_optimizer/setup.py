from setuptools import setup

setup(
    name="ems_optimizer",
    version="0.1.0",
    packages=["ems_optimizer"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/ems_optimizer"]),
        ("share/ems_optimizer", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description="Fixed Horizon Control optimiser node (CasADi).",
    license="Apache-2.0",
    entry_points={"console_scripts": ["optimizer_node = ems_optimizer.optimizer_node:main"]},
)
