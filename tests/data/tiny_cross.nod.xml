<?xml version="1.0" encoding="UTF-8"?>
<!-- One four-arm junction "c" with 60 m arms, one lane per direction, sidewalks, crossings. -->
<nodes xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/nodes_file.xsd">
    <node id="c" x="0.0" y="0.0" type="priority"/>
    <node id="e" x="60.0" y="0.0" type="priority"/>
    <node id="n" x="0.0" y="60.0" type="priority"/>
    <node id="w" x="-60.0" y="0.0" type="priority"/>
    <node id="s" x="0.0" y="-60.0" type="priority"/>
</nodes>
