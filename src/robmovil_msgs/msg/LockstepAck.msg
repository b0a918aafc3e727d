# A node's acknowledgement to a lock-step simulator (omni_sim_node with sync: true), published
# on /lockstep/ack each time the node has nothing left to do:
#   "at sim time header.stamp I have processed every message I took and every timer that was
#    due; these are my message counts since I started".
# The simulator advances its clock only when every node it waits for whose next timer is due
# has answered for the current instant and, for every subscription listed, `received` has
# caught up with the messages that the simulator and those nodes have published on that topic
# (/clock excepted: the stamp says it). A node with no timer due need not answer a clock that
# changed nothing else. The README's "Lock-step simulation" section describes the protocol.
std_msgs/Header header           # stamp: the node's ROS clock (the last /clock it processed)
string node                      # fully qualified node name, e.g. /ekf_localizer
int64 next_timer_ns              # [ns] sim time of the node's next timer call; -1: no timer
string[] subscription_topics     # one entry per subscription (a topic may repeat)
uint64[] received                # messages taken by each subscription since it was created
string[] publisher_topics        # one entry per publisher
uint64[] published               # messages sent by each publisher since it was created
# Discovery, reported until the run starts (may be empty afterwards):
uint32[] matched_publishers      # publishers matched by each subscription
uint32[] matched_subscriptions   # subscriptions matched by each publisher
