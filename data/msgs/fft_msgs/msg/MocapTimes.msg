# The exact fleet-clock times of motion-capture samples recorded together (topic /run/mocap_times).
# The /vicon/ TransformStamped stamps (capture) and log times (arrival) are these rounded to the
# nanosecond. A replay that must hand the guidance the very same floating-point times as the run
# did, at the very moments the run first saw each sample, reads them here. Other readers can
# ignore this topic.
std_msgs/Header header        # stamp: when these samples were recorded (the run loop saw them)
float64[] samples             # 4 values per sample: vehicle index (in RunInfo.vehicles),
                              # capture time s, arrival time s, time the run loop first saw it s
