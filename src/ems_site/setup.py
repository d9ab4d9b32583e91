from setuptools import setup

setup(
    name="ems_site",
    version="0.1.0",
    packages=["ems_site"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/ems_site"]),
        ("share/ems_site", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description="A site: its folder format, loader, checker, importer and data providers.",
    license="Apache-2.0",
)
