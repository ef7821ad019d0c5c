from glob import glob

from setuptools import find_packages, setup

package_name = "snn_policy"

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
        "LIF spiking-neural-network policy node: answers plant states with discrete actions; "
        "and the trained network as a robot controller node (JointState in, effort out)."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "snn_policy_node = snn_policy.policy_node:main",
            "snn_controller_node = snn_policy.controller_node:main",
        ],
    },
)
