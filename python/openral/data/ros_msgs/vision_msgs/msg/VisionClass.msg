# A class a detector knows: its number and its name.
uint16 class_id
string class_name
