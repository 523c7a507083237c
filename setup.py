from glob import glob

from setuptools import find_packages, setup

package_name = "nr_reloc"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "bench", "bench.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="nr_reloc maintainers",
    maintainer_email="maintainers@nr-reloc.dev",
    description="Camera relocalization by neural routing through space partitions",
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
    entry_points={
        "console_scripts": [
            "reloc_node = nr_reloc.node.main:main",
            "nr-reloc = nr_reloc.cli:main",
        ],
    },
)
