# Where a detector's class database is (published latched, alongside its results).
std_msgs/Header header
string method
string database_location
int32 database_version
