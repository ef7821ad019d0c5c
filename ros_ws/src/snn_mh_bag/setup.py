from glob import glob

from setuptools import find_packages, setup

package_name = "snn_mh_bag"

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
    description="rosbag2 recorder, bag recovery and bag reports for the MH-SNN training graph.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "recorder_node = snn_mh_bag.recorder_node:main",
            "bag_recover = snn_mh_bag.recover:main",
            "bag_report = snn_mh_bag.report:main_report",
            "bag_compare = snn_mh_bag.report:main_compare",
            "bag_reeval = snn_mh_bag.report:main_reeval",
            "bag_check = snn_mh_bag.report:main_check",
        ],
    },
)
