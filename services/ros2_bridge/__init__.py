"""The ROS 2 bridge: a gantry's scenes, plans and state as ROS 2 topics over rmw_zenoh, and MCAP recordings.

Depends only on `shared` (messages, wire codec, Zenoh helpers, machine geometry): it translates grasp,
perception and motion messages without importing those services.
"""
