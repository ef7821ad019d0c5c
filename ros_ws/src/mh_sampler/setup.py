from glob import glob

from setuptools import find_packages, setup

package_name = "mh_sampler"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="MH-SNN maintainers",
    maintainer_email="maintainers@example.org",
    description=(
        "Reward-driven Metropolis-Hastings sampler node: proposes SNN parameters and "
        "accepts/rejects them on episode returns."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "mh_sampler_node = mh_sampler.sampler_node:main",
            "evaluator_node = mh_sampler.evaluator_node:main",
        ],
    },
)
