<?xml version="1.0" encoding="UTF-8"?>
<!-- Two dead-end nodes 100 m apart: one straight road, two lanes per direction. -->
<nodes xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/nodes_file.xsd">
    <node id="a" x="0.0" y="0.0" type="priority"/>
    <node id="b" x="100.0" y="0.0" type="priority"/>
</nodes>
