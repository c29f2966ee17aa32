# A LeafGrasp wire message (shared/wire.py: "LGW1", JSON header, raw arrays) kept byte for byte in a
# recording, so that `leafgrasp replay` can feed the very scene back to a grasp planner.
std_msgs/Header header
string key                      # the Zenoh key it travelled on
string schema                   # leafgrasp.<name>/<version>
uint8[] data
