# How the recording ended (topic /run/end), written by the recorder when it closes.
std_msgs/Header header        # stamp: last fleet-clock time recorded
string outcome                # "completed", "exception", "SIGINT", "SIGTERM", "exit"
string detail                 # exception type and message, if any
