<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="0.347687" y="-98.795383" z="97.943815" active="1" name="chin"/>
 <point x="-12.428538" y="-42.451580" z="97.754338" active="1" name="mouth_left"/>
 <point x="39.153788" y="-54.031903" z="108.706159" active="1" name="mouth_right"/>
 <point x="15.800251" y="-18.468179" z="125.110458" active="1" name="nose_tip"/>
 <point x="-7.042525" y="26.279882" z="73.655988" active="1" name="left_eye_left"/>
 <point x="13.953458" y="17.816745" z="91.648796" active="1" name="left_eye_right"/>
 <point x="29.466110" y="17.471470" z="104.706316" active="1" name="nose_bridge"/>
 <point x="45.078033" y="10.942689" z="99.964391" active="1" name="right_eye_left"/>
 <point x="76.477408" y="5.731871" z="93.033175" active="1" name="right_eye_right"/>
</PickedPoints>
